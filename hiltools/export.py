"""``hil record export FILE --to csv|mat|mf4``: a record for the tools a lab already uses.

Every format carries the same columns, one per sample, each with its unit:

    k                  sample number
    t_s                sample time k*T, s
    <signal>           every input in engineering units (x_mm, x_mm_s, forces_x_N, ...)
    <output>_requested_V, <output>_applied_V   the controller's command and what went to the DAC
    faults             latched-fault bits (the bit of each fault in the file's metadata)
    clipped, missed    per-output clamp bits; 1 when no valid command came
    wall_s, late_us, turnaround_us, overrun, late_inputs   the loop's timing
    <trace name>       the controller's own values (unit from the name's suffix: _N, _mm, _mm_s, _V, ...)

and the metadata: the rig (resolved, JSON), software version, mode, schema version, sample
period, and the safety events (k, kind, detail, latched).

- **csv**: row 1 the column names, row 2 their units, then one row per sample (``nan`` where a
  value is absent); ``np.loadtxt(f, delimiter=",", skiprows=2)`` reads the numbers. The events go
  to ``<name>.events.csv`` beside it, the metadata to ``<name>.meta.json``.
- **mat** (``scipy.io.savemat``, MATLAB 5 format): one variable per column, ``units`` (a struct
  column -> unit), ``meta`` (a struct) and ``events`` (a struct array). In MATLAB
  ``r = load('run.mat'); plot(r.t_s, r.x_mm)``.
- **mf4** (asammdf, ASAM MDF 4): one channel per column with its unit, time = ``t_s``; the
  metadata in the file comment, the events as a channel group of their own. It opens in
  asammdf's GUI, CANape and the tools that read MDF.
"""
from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np

from hilconf import deferred

from .records import load

FORMATS = ("csv", "mat", "mf4")
#: Units of the controller's trace values, from the end of their names.
_SUFFIX_UNITS = (("_mm_s", "mm/s"), ("_um", "um"), ("_mm", "mm"), ("_N", "N"), ("_V", "V"), ("_s", "s"),
                 ("_rpm", "rpm"), ("_mode", ""))


class ExportError(RuntimeError):
    """A record that cannot be exported as asked (the format, the destination)."""


def trace_unit(name: str) -> str:
    for suffix, unit in _SUFFIX_UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def columns(r: dict) -> list[tuple[str, str, np.ndarray]]:
    """(name, unit, values) of every exported column, in the order above."""
    cols = [("k", "", r["k"]), ("t_s", "s", r["t_s"])]
    cols += [(n, u, r["signals"][:, j]) for j, (n, u) in enumerate(zip(r["signal_names"], r["signal_units"]))]
    for j, n in enumerate(r["output_names"]):
        cols += [(f"{n}_requested_V", "V", r["requested"][:, j]), (f"{n}_applied_V", "V", r["applied"][:, j])]
    cols += [("faults", "bits", r["faults"]), ("clipped", "bits", r["clipped"]), ("missed", "0/1", r["missed"]),
             ("wall_s", "s", r["wall_s"]), ("late_us", "us", r["late_us"]), ("turnaround_us", "us", r["turnaround_us"]),
             ("overrun", "samples", r["overrun"]), ("late_inputs", "inputs", r["late_inputs"])]
    taken = {c[0] for c in cols}
    for j, n in enumerate(r["trace_names"]):
        name = n if n not in taken else f"controller_{n}"
        cols.append((name, trace_unit(n), r["trace"][:, j]))
    return cols


def metadata(r: dict) -> dict:
    a = r["attrs"]
    return {"rig": json.loads(a["rig"]) if isinstance(a.get("rig"), str) else a.get("rig"),
            "rig_name": a.get("rig_name"), "software_version": a.get("software_version"), "mode": a.get("mode"),
            "schema_version": a.get("schema_version"), "sample_period_s": a.get("sample_period_s"),
            "created": a.get("created"), "fault_bits": dict(r["fault_bits"])}


def export(record: str | Path, to: str, out: str | Path | None = None) -> Path:
    """Write ``record`` as ``to`` (csv, mat, mf4) to ``out`` (default: beside it, new extension)."""
    if to not in FORMATS:
        raise ExportError(f"--to {to!r} is not a format; allowed: {', '.join(FORMATS)}")
    src = Path(record)
    dest = Path(out) if out is not None else src.with_suffix(f".{to}")
    if dest.resolve() == src.resolve():
        raise ExportError(f"{dest} is the record itself; name another file (--out)")
    if dest.suffix.lower() != f".{to}":
        raise ExportError(f"--out {dest}: a {to} file must end in .{to}")
    if not dest.parent.is_dir():
        raise ExportError(f"--out {dest}: the folder {dest.parent} does not exist")
    try:
        r = load(src)
    except (FileNotFoundError, OSError, KeyError) as exc:
        raise ExportError(f"{src} cannot be read as a record: {exc}") from None
    cols, meta = columns(r), metadata(r)
    tmp = dest.with_name(f".{dest.name}.part")          # an existing file is replaced only by a complete one
    try:
        {"csv": _csv, "mat": _mat, "mf4": _mf4}[to](tmp, cols, meta, r["events"], dest)
        tmp.replace(dest)
    finally:
        tmp.unlink(missing_ok=True)
    return dest


def _csv(tmp: Path, cols, meta: dict, events: list, dest: Path) -> None:
    n = len(cols[0][2])
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([c[0] for c in cols])
        w.writerow([c[1] for c in cols])
        data = [c[2] for c in cols]
        for i in range(n):
            w.writerow([_cell(col[i]) for col in data])
    with open(dest.with_suffix(".events.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["k", "kind", "detail", "latched"])
        for e in events:
            w.writerow([e["k"], e["kind"], e["detail"], int(e["latched"])])
    dest.with_suffix(".meta.json").write_text(json.dumps(meta, indent=2, default=str))


def _cell(v) -> str:
    if isinstance(v, (np.integer, int)):
        return str(int(v))
    return repr(float(v))          # shortest form that reads back to the same double ("nan" where absent)


def _mat_name(name: str) -> str:
    """A MATLAB identifier: a letter first, then letters, digits, _; at most 63 characters."""
    s = re.sub(r"\W", "_", name)
    if not s[:1].isalpha():
        s = "v_" + s
    return s[:63]


def _mat(tmp: Path, cols, meta: dict, events: list, dest: Path) -> None:
    import scipy.io

    out, units = {}, {}
    for name, unit, values in cols:
        key = _mat_name(name)
        out[key] = np.asarray(values).reshape(-1, 1)
        units[key] = unit
    out["units"] = units
    out["meta"] = {k: (json.dumps(v) if isinstance(v, (dict, list)) else ("" if v is None else v)) for k, v in meta.items()}
    ev = np.zeros((len(events), 1), dtype=[("k", object), ("kind", object), ("detail", object), ("latched", object)])
    for i, e in enumerate(events):
        ev[i, 0] = (float(e["k"]), e["kind"], e["detail"], float(e["latched"]))
    out["events"] = ev
    with open(tmp, "wb") as fh:
        scipy.io.savemat(fh, out, do_compression=True, long_field_names=True)


def _mf4(tmp: Path, cols, meta: dict, events: list, dest: Path) -> None:
    asammdf = deferred.load("asammdf")   # (kept out of python-can's import: hilconf.deferred)
    MDF, Signal = asammdf.MDF, asammdf.Signal

    t = np.asarray(cols[1][2], dtype=np.float64)
    mdf = MDF(version="4.10")
    mdf.header.comment = json.dumps(meta, default=str)
    mdf.append([Signal(np.asarray(v), t, name=name, unit=unit) for name, unit, v in cols if name != "t_s"],
               comment="samples: one row per gateway sample")
    if events:
        T = meta.get("sample_period_s") or 1e-3
        te = np.array([e["k"] * T for e in events], dtype=np.float64)
        mdf.append([Signal(np.array([e["k"] for e in events], dtype=np.int64), te, name="event_k"),
                    Signal(np.array([e["kind"].encode() for e in events]), te, name="event_kind", encoding="utf-8"),
                    Signal(np.array([e["detail"].encode() for e in events]), te, name="event_detail", encoding="utf-8"),
                    Signal(np.array([int(e["latched"]) for e in events], dtype=np.uint8), te, name="event_latched")],
                   comment="events: every safety intervention")
    try:
        saved = Path(mdf.save(tmp, overwrite=True))
    finally:
        mdf.close()
    if saved != tmp:                                    # (asammdf may pick the name itself)
        saved.replace(tmp)
