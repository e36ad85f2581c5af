# The documentation site: `.venv/bin/mkdocs build --strict` (tests/unit/test_docs.py builds it so,
# warnings as errors: a broken link or a page missing from nav fails the suite); `mkdocs serve`.
site_name: HIL gateway for manufacturing control research
docs_dir: docs
site_dir: site
theme:
  name: mkdocs
markdown_extensions:
  - tables
  - fenced_code
  - toc:
      permalink: true
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Using it:
      - Commands: usage.md
      - Run it on a lab PC: lab-pc.md
      - Write your own controller: tutorial-controller.md
      - Tools around the loop: tools.md
  - How it works:
      - Architecture: architecture.md
      - The wire: wire.md
      - Virtual devices: virtual-devices.md
      - The gateway and safety: gateway.md
      - The per-sample path: per-sample-path.md
      - A hostile bus and a long day: hostile-bus.md
      - Extension points: extending.md
  - The papers:
      - Paper I: paper1.md
      - Paper II: paper2.md
      - Paper III off line: paper3-offline.md
      - Paper III through the gateway: paper3-gateway.md
  - Trusting the results:
      - Golden figures: golden.md
      - Benchmarks: benchmarks.md
      - Testing: testing.md
