"""The documentation: the mkdocs site builds with warnings as errors (a broken link or anchor, a page
left out of the nav fail it), and the README stays a newcomer's page."""
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def build(root: Path, site: Path) -> subprocess.CompletedProcess:
    """``mkdocs build --strict`` (not with -q: quiet, mkdocs no longer counts the warnings strict mode
    aborts on, and a broken link passes)."""
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(root / "mkdocs.yml"),
                           "-d", str(site)], capture_output=True, text=True, timeout=120)


def test_the_docs_build_with_warnings_as_errors(tmp_path):
    r = build(ROOT, tmp_path / "site")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "site" / "tutorial-controller" / "index.html").is_file()


def test_a_broken_link_or_a_page_left_out_fails_the_build(tmp_path):
    for case, edit in (("link", lambda d: (d / "lab-pc.md").write_text((d / "lab-pc.md").read_text() + "\n[x](nowhere.md)\n")),
                       ("anchor", lambda d: (d / "lab-pc.md").write_text((d / "lab-pc.md").read_text() + "\n[x](wire.md#no-such)\n")),
                       ("nav", lambda d: (d / "orphan.md").write_text("# Orphan\n"))):
        root = tmp_path / case
        shutil.copytree(ROOT / "docs", root / "docs")
        shutil.copy(ROOT / "mkdocs.yml", root / "mkdocs.yml")
        edit(root / "docs")
        r = build(root, root / "site")
        assert r.returncode != 0, case


def test_the_readme_is_a_newcomers_page_and_its_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert not re.search(r"\bissues? [0-9]", text), "history goes to CHANGELOG.md, not the README"
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if not target.startswith("http"):
            assert (ROOT / target).is_file(), target
