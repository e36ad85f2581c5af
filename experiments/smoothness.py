"""How smooth a command is: the figures a servo engineer reads before sending it to an amplifier.

For each output, over a window of samples (a mask over the record):

- ``step_rms_V``: the RMS of the step ``u(k) - u(k-1)`` between consecutive samples, V. A command
  that moves the table at a few mm/s and holds it to a micrometre steps by millivolts; one that
  chatters steps by volts.
- ``reversing_steps``: the share of steps that reverse the previous one, both larger than
  ``REVERSAL_CODES`` DAC codes (a step smaller than that is the DAC's own resolution, not a
  reversal). A command alternating at the sampling rate reverses ~100 % of its steps; a smooth one
  reverses few.
- ``power_above_quarter_fs``: the share of the command's variation (its power once the
  straight-line trend of each contiguous stretch of the window is taken out, the stretch under a
  Hann window so that its slow curvature does not leak into the high bins) that lies above a
  quarter of the sampling rate (250 Hz at 1 kHz): where a 10 ms feed drive no longer follows, and
  where a motor whines. A strict figure: a command that barely varies has its share taken of very
  little, so read it beside the next.
- ``above_quarter_fs_rms_V``: the RMS of that part above 250 Hz, V: the volts of whine.
- ``samples``: how many samples the window held.

A window with fewer than ``MIN_STRETCH`` consecutive samples in a stretch leaves that stretch out of
the power figure (too short to have a spectrum). None where a figure has no sample to come from.
"""
from __future__ import annotations

import numpy as np
from scipy.signal import detrend

#: the DAC's code, V: the rig's +-10 V, 16-bit converter (Paper I's PXI-6711 is 12-bit: 4.9 mV)
DAC_CODE_V = 20.0 / 65536
#: steps at most this many codes are the DAC's resolution, not a reversal
REVERSAL_CODES = 3
#: the shortest stretch of consecutive samples whose spectrum is taken
MIN_STRETCH = 64


def stretches(mask: np.ndarray) -> list[tuple[int, int]]:
    """The ``[start, end)`` index ranges of the runs of True in ``mask``."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def one(u: np.ndarray, mask: np.ndarray, T: float, code_V: float = DAC_CODE_V) -> dict:
    """The smoothness figures (module docstring) of one output ``u`` (V) over ``mask``, at period ``T`` s."""
    u = np.asarray(u, float)
    mask = np.asarray(mask, bool) & np.isfinite(u)
    steps, pairs, rev, hf, total, spectra, n_hf = [], 0, 0, 0.0, 0.0, 0, 0
    thr = REVERSAL_CODES * code_V
    for a, b in stretches(mask):
        if b - a < 2:
            continue
        d = np.diff(u[a:b])
        steps.append(d)
        if len(d) >= 2:
            pairs += len(d) - 1
            rev += int(np.count_nonzero((d[1:] * d[:-1] < 0) & (np.abs(d[1:]) > thr) & (np.abs(d[:-1]) > thr)))
        if b - a >= MIN_STRETCH:
            n = b - a
            # a Hann window keeps a stretch's slow curvature from leaking into the bins above fs/4;
            # divided by its mean square, the bins still sum to n x the mean square (Parseval)
            w = np.hanning(n)
            P = np.abs(np.fft.fft(w * detrend(u[a:b]))) ** 2 / (n * float(np.mean(w * w)))
            hf += float(P[np.abs(np.fft.fftfreq(n, T)) > 0.25 / T].sum())
            total += float(P.sum())
            spectra += 1
            n_hf += n
    d = np.concatenate(steps) if steps else np.zeros(0)
    return {"step_rms_V": round(float(np.sqrt(np.mean(d * d))), 4) if len(d) else None,
            "reversing_steps": round(rev / pairs, 4) if pairs else None,
            "power_above_quarter_fs": (round(hf / total, 4) if total > 0 else 0.0) if spectra else None,
            "above_quarter_fs_rms_V": round(float(np.sqrt(hf / n_hf)), 4) if spectra else None,
            "samples": int(mask.sum())}


def of_outputs(applied: np.ndarray, names: list[str], windows: dict[str, np.ndarray], T: float,
               only: tuple[str, ...] | None = None) -> dict:
    """``{output: {window: figures}}`` for the record's applied outputs (columns of ``applied``, V)."""
    out = {}
    for j, name in enumerate(names):
        if only is not None and name not in only:
            continue
        out[name] = {w: one(applied[:, j], m, T) for w, m in windows.items()}
    return out


def worst(sm: dict, window: str = "steady") -> dict:
    """The largest of each figure over the outputs, in ``window``: what a golden tolerance holds."""
    keys = ("step_rms_V", "reversing_steps", "power_above_quarter_fs", "above_quarter_fs_rms_V")
    vals = {k: [f[window][k] for f in sm.values() if f.get(window, {}).get(k) is not None] for k in keys}
    return {k: (max(v) if v else None) for k, v in vals.items()}
