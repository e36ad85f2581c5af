"""A rig's dynamics identified through the gateway: the CNC's feed axes, the paste's bulk-velocity
line (Paper III), the milling force model (Paper II)."""
from __future__ import annotations

import json
import sys
import tempfile

import numpy as np

from drivers.machines import need
from hiltools import launch
from hiltools.identify import identify_cnc, identify_paste_record

from ..command import RIG, CommandError, arg, command, hand_over, verb_help

verb_help("identify", "identify a rig's dynamics through the gateway")
IDENTIFY_RUN = (*RIG,
       arg("--mode", choices=("realtime", "lockstep"), default="lockstep"),
       arg("--devices", choices=("auto", "virtual", "none"), default="auto",
           help="start the virtual devices (auto: when the rig is virtual)"),
       arg("--record", default=None, help="keep the record here (default: a temporary file)"),
       arg("--json", action="store_true"))


@command("identify cnc", "tau and K of both feed axes (a step excitation through the gateway)", IDENTIFY_RUN,
         arg("--duration", type=float, default=6.0, help="seconds of excitation (default 6)"))
def cnc(args) -> int:
    launch.show_progress(not args.json, "hil identify cnc")
    rig, over = launch.load_private(args.rig, args.overrides, "identify")
    _drives(rig, "cnc", "hil identify cnc (it drives the two feed axes)")
    if not args.duration > 0:
        raise CommandError(f"--duration {args.duration}: must be > 0 s")
    tmp, record = _record_path(args, "identify.h5")
    try:
        res = identify_cnc(rig, args.rig, over, args.mode, record, args.duration, _start_devices(args, rig))
    finally:
        if tmp is not None:
            tmp.cleanup()
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for a, v in res.items():
            print(f"{a}: tau = {v['tau_s'] * 1e3:.3f} ms, K = {v['K']:.4f} (mm/s)/V "
                  f"(Coulomb {v['coulomb_mm_s']:.3f} mm/s, {v['samples_used']} samples, rms {v['fit_rms_um']:.3f} um)")
    return 0


@command("identify paste", "the bulk-velocity line of the paste, V_a = slope F + offset (Paper III)", IDENTIFY_RUN,
         arg("--plot", default=None, metavar="PNG", help="the points and the fitted line"),
         arg("--points", type=int, default=5, help="steady points over 350-700 N (default 5, 2..50)"))
def paste(args) -> int:
    launch.show_progress(not args.json, "hil identify paste")
    rig, over = launch.load_private(args.rig, args.overrides, "identify")
    _drives(rig, "fef", "hil identify paste (it drives the ram against the load cell)")
    if not 2 <= args.points <= 50:
        raise CommandError(f"--points {args.points}: allowed 2..50")
    tmp, record = _record_path(args, "paste.h5")
    # the controller decides the run's length (each point held until steady); the gateway stops at
    # its bye, or after an hour of samples at most
    print("hil identify paste: probing two forces, then ram-velocity steps held until the force is steady ...",
          file=sys.stderr, flush=True)
    gw, ctl = launch.run_session(rig, args.rig, over, args.mode, record, 3600.0, "paste-id", [f"points={args.points}"],
                                 start_devices=_start_devices(args, rig), gateway_extra=["--stop-on-bye"],
                                 timeout_s=1800.0)
    try:
        st = ctl.last_json() or {}
        if ctl.popen.returncode != 0 or st.get("failed"):
            print(f"hil: error: paste identification failed: {st.get('failed') or ''.join(ctl.errors[-5:])}", file=sys.stderr)
            if tmp is not None:
                print(f"hil: the record is kept in {record}", file=sys.stderr)
                tmp = None
            return 1
        res = identify_paste_record(record, st["points"])
        res["probe"] = st.get("probe")
        res["unsteady_points"] = sum(1 for p in res["points"] if not p["steady"])
        if args.plot:
            plot_paste(res, args.plot)
    finally:
        if tmp is not None:
            tmp.cleanup()
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"V_a = {res['slope_um_s_per_N']:.4f} (um/s)/N * F {res['offset_um_s']:+.2f} um/s  (R^2 {res['r2']:.4f}, "
              f"{len(res['points'])} points)")
        for p in res["points"]:
            print(f"  {p['speed_mm_s'] * 1e3:8.3f} um/s  {p['force_N']:7.1f} N  drift {p['drift_N_s']} N/s"
                  f"{'' if p['steady'] else '  (not steady: max_hold_s reached)'}")
    return 1 if res["unsteady_points"] else 0


hand_over("identify milling", "the force model, eq. (18) of Paper II (hil identify milling --help)",
          "experiments.__main__:main", ("identify", "milling"))


def _drives(rig, machine: str, what: str) -> None:
    """Refused before anything moves when ``rig`` lacks what ``machine`` needs."""
    try:
        need(machine, {s.name: s.kind for s in rig.drivers.specs}, what)
    except ValueError as exc:
        raise CommandError(f"rig {rig.name} ({rig.machine}): {exc}") from exc


def _start_devices(args, rig) -> bool:
    return args.devices == "virtual" or (args.devices == "auto" and launch.is_virtual(rig))


def _record_path(args, name: str):
    """(temporary directory or None, record path): ``--record`` if given, else a temporary file."""
    if args.record is not None:
        return None, args.record
    tmp = tempfile.TemporaryDirectory(prefix="hil-identify-")
    return tmp, f"{tmp.name}/{name}"


def plot_paste(res: dict, path: str) -> None:
    """The steady points and the fitted line, as a PNG."""
    import matplotlib  # (here: the identification itself needs no plotting library)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    F = np.array([p["force_N"] for p in res["points"]])
    V = np.array([p["speed_mm_s"] * 1e3 for p in res["points"]])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(F, V, "o", label="steady points (ram-velocity control)")
    f = np.linspace(0, max(F.max() * 1.1, 1.0), 200)
    # the bulk velocity is max(0, line): below the line's zero the paste does not flow
    ax.plot(f, np.maximum(0.0, res["slope_um_s_per_N"] * f + res["offset_um_s"]), "-",
            label=f"V_a = max(0, {res['slope_um_s_per_N']:.4f} (um/s)/N F {res['offset_um_s']:+.2f} um/s), "
                  f"R^2 {res['r2']:.4f}")
    ax.set_title("paste bulk velocity (hil identify paste)")
    ax.set_xlabel("steady extrusion force (N)")
    ax.set_ylabel("ram velocity (um/s)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
