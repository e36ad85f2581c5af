"""Paper III's explicit MPC: a neural approximation of the NMPC of eq. (13), evaluated in numpy.

The network maps the NMPC's inputs (:data:`controllers.nmpc.INPUTS`: ``dV_r`` mm/s, ``F_r`` N,
``V_ref`` mm/s, ``F_ref`` N, ``d_hat`` N/s) to the first control move ``V_c`` (V), one network per
emphasis of eq. (14) (``velocity``: ``q_dF = 0``; ``force``: ``q_dF = q_dF_max``). It is trained off
line by ``hil build empc`` (:mod:`experiments.paper3.empc`: the grid of NMPC solutions on Dask, torch for
the fit); this module is what the loop runs, and never imports torch.

**Domain** (:data:`DOMAIN`, the box the grid covers and the network is valid on): Paper III gives
``V_r`` in [-3.30, 3.30] mm/s, ``F_r`` in [0, 1000] N, ``d_hat`` in [-25000, 10000] N/s. The
velocity error ``dV_r`` takes the ram's range, the force reference the machine's 800 N limit. The
velocity reference ``V_ref`` is the PMAC's ram reference, an extrusion speed, 0 to
:data:`V_REF_MAX_MM_S` = 0.5 mm/s: that is the full scale of the channel that carries it (10 V =
0.5 mm/s on both FEF rig files; a larger reference cannot reach the controller), and 46 times the
fastest extrusion Paper III's process allows (its nozzle velocity ``V_n = (r_p/r_n)^2 V_r`` must stay
under the 25.4 mm/s table limit: ``V_r`` <= 0.011 mm/s with the 0.609 mm nozzle, the largest it
uses). An earlier domain took ``V_ref`` to the ram's 3.30 mm/s: there the steady voltage comes
within 0.1 V of the bound, the NMPC's later moves saturate, and the 20 sigmoids rounded that kink
off by up to 0.032 V on held-out points, where no extrusion ever runs.
An input outside the box is clamped onto it before the network sees it, and the caller is told
(:attr:`Evaluation.clamped`): a network does not extrapolate, and the loop must know when it asked.

**Artifact** (one ``.npz``, no pickles): for each emphasis and network the layer arrays
``{emphasis}/{network}/W{i}``, ``b{i}`` (``W`` as ``(out, in)``, inputs normalised to [-1, 1] over the
domain, the output normalised by ``u_max_V``), and ``meta``, a JSON string: the format version, the
key, the inputs and domain, the activation, the output clamp, the model, the NMPC settings, the
grid, the failed solves, the training and the held-out validation figures. It lives under
``$HIL_CACHE/empc/<key>/empc.npz``, the key a hash of everything it depends on (:func:`spec_key`),
so a changed model, weight, domain or grid never loads a stale network.

**Evaluation**: the normalisation is folded into the first layer at load, and the sigmoid layers
are evaluated as ``tanh`` with the factor 1/2 folded into the weights (``sigmoid(a) = 1/2 + tanh(a/2)/2``,
exact, not an approximation); every buffer is allocated once.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from hilconf import artifacts

from .extrusion import D_HAT_DOMAIN_N_S, ExtrusionModel
from .nmpc import INPUTS, NmpcSettings

EMPC_FORMAT = 1
#: The velocity reference's upper end, mm/s: the PMAC ram-reference channel's full scale (docstring).
V_REF_MAX_MM_S = 0.5
#: Paper III's domain (see the module docstring), in the order of INPUTS.
DOMAIN = {
    "dV_r_mm_s": (-3.30, 3.30),
    "F_r_N": (0.0, 1000.0),
    "V_ref_mm_s": (0.0, V_REF_MAX_MM_S),
    "F_ref_N": (0.0, 800.0),
    "d_hat_N_s": D_HAT_DOMAIN_N_S,
}
#: Eq. (14)'s two ends: the force weight as a fraction of q_dF_max.
EMPHASES = {"velocity": 0.0, "force": 1.0}
#: The grid's points per axis, as multiples of ``points_per_axis`` N, for each emphasis; 0: the
#: solution does not depend on that input at all, so it is not an input of that emphasis' network
#: (its first-layer weights are zero) and the grid holds it at the domain's middle. Exactly so
#: under velocity emphasis: with ``q_dF = 0`` neither the cost nor ``dV_r``'s dynamics involve the
#: force, so ``u*`` is a function of ``dV_r`` and ``V_ref`` alone (to 1e-10 V, measured). Given those
#: inputs on two grid values each instead, the network bent between them: held-out error 0.06-0.17 V
#: where the grid's own was 0.014-0.022 V. Under force emphasis every input matters (the ram's
#: velocity only as ``V_r = dV_r + V_ref``, but a network shown two ends of ``V_ref`` does not learn
#: that: measured, it doubled the held-out error between them). The held-out points, uniform over
#: all five inputs, check all of it. The points go where ``u*`` leaves its bounds: a band ~0.7 mm/s
#: wide in ``dV_r`` (velocity) and ~40 N wide in ``F_r - F_ref`` (force).
GRID_FACTORS = {
    "velocity": {"dV_r_mm_s": 32, "F_r_N": 0, "V_ref_mm_s": 8, "F_ref_N": 0, "d_hat_N_s": 0},
    "force": {"dV_r_mm_s": 1, "F_r_N": 4, "V_ref_mm_s": 1, "F_ref_N": 4, "d_hat_N_s": 1},
}
#: The training schedule per emphasis (experiments/paper3/empc.py): Adam, then L-BFGS on the squared
#: error, then L-BFGS on its fourth power (the largest errors weigh more: held-out maximum 0.057 ->
#: 0.032 V under velocity emphasis, 1.42 -> 1.19 V under force emphasis, measured).
TRAINING = {"velocity": {"adam_steps": 1500, "lbfgs_steps": 2000, "l4_steps": 4000},
            "force": {"adam_steps": 1500, "lbfgs_steps": 2000, "l4_steps": 1000}}
#: The networks trained: the paper's one hidden layer of 20 sigmoid units, and a larger one.
NETWORKS = {"paper": (20,), "large": (40,)}
BUILD_COMMAND = "hil build empc"


class EmpcArtifactError(Exception):
    """The explicit MPC artifact is missing, unreadable or built for other inputs."""


@dataclass(frozen=True)
class EmpcSpec:
    """Everything the artifact depends on (its key is a hash of this)."""

    model: ExtrusionModel = field(default_factory=ExtrusionModel)
    nmpc: NmpcSettings = field(default_factory=NmpcSettings)
    points_per_axis: int = 6
    chunk_points: int = 256
    validation_points: int = 2000
    seed: int = 0
    networks: tuple = tuple(NETWORKS.items())
    train_scale: float = 1.0          # every training stage's steps times this (quick trial builds)

    def __post_init__(self):
        if not 2 <= self.points_per_axis <= 16:
            raise ValueError(f"points_per_axis = {self.points_per_axis}: allowed 2..16 "
                             f"(the force grid has 16 N^5 points: 124,416 at N = 6)")
        if not 1 <= self.chunk_points <= 100_000:
            raise ValueError(f"chunk_points = {self.chunk_points}: allowed 1..100000")
        if not 0.01 <= self.train_scale <= 10.0:
            raise ValueError(f"train_scale = {self.train_scale}: allowed 0.01..10")
        if not 10 <= self.validation_points <= 1_000_000:
            raise ValueError(f"validation_points = {self.validation_points}: allowed 10..1000000")

    def counts(self, emphasis: str) -> list[int]:
        """Points on each axis of the emphasis' grid (:data:`GRID_FACTORS`), in the order of INPUTS."""
        f = GRID_FACTORS[emphasis]
        return [max(2, f[n] * self.points_per_axis) if f[n] else 1 for n in INPUTS]

    def used(self, emphasis: str) -> list[bool]:
        """Which inputs the emphasis' network takes (:data:`GRID_FACTORS`)."""
        return [GRID_FACTORS[emphasis][n] > 0 for n in INPUTS]

    def grid_points(self, emphasis: str) -> int:
        return int(np.prod(self.counts(emphasis)))

    def q_dF(self, emphasis: str) -> float:
        return EMPHASES[emphasis] * self.nmpc.q_dF_max

    def axes(self, emphasis: str) -> list[np.ndarray]:
        """The equidistant grid's axes for one emphasis, in the order of INPUTS."""
        return [np.linspace(*DOMAIN[n], c) if c > 1 else np.array([0.5 * sum(DOMAIN[n])])
                for n, c in zip(INPUTS, self.counts(emphasis))]

    def grid_key(self) -> str:
        """The hash of what the grid of NMPC solutions depends on."""
        blob = {"v": EMPC_FORMAT, "model": asdict(self.model), "nmpc": asdict(self.nmpc),
                "domain": {k: list(v) for k, v in DOMAIN.items()}, "emphases": EMPHASES, "factors": GRID_FACTORS,
                "n": self.points_per_axis, "chunk": self.chunk_points}
        return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:16]

    def key(self) -> str:
        """The hash of what the trained artifact depends on (the grid, the training, the validation)."""
        blob = {"grid": self.grid_key(), "val": self.validation_points, "seed": self.seed, "training": self.training(),
                "networks": [[n, list(h)] for n, h in self.networks]}
        return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:16]

    def training(self) -> dict:
        """:data:`TRAINING` with every stage's steps scaled by ``train_scale``."""
        return {e: {k: max(1, round(v * self.train_scale)) if v else 0 for k, v in t.items()} for e, t in TRAINING.items()}

    def set_pairs(self) -> list[str]:
        """The ``--set KEY=VALUE`` pairs of the model and NMPC settings that differ from the defaults."""
        out = []
        for obj, cls in ((self.model, ExtrusionModel), (self.nmpc, NmpcSettings)):
            base = cls()
            for f in fields(cls):
                v = getattr(obj, f.name)
                if v != getattr(base, f.name):
                    out.append(f"{f.name}={json.dumps(v)}")
        return out

    def command(self) -> str:
        """The command that builds this artifact."""
        extra = "" if self.points_per_axis == EmpcSpec.points_per_axis else f" --points-per-axis {self.points_per_axis}"
        extra += "".join(f" --set {kv}" for kv in self.set_pairs())
        if self.validation_points != EmpcSpec.validation_points:
            extra += f" --validation-points {self.validation_points}"
        if self.train_scale != EmpcSpec.train_scale:
            extra += f" --train-scale {self.train_scale:g}"
        return BUILD_COMMAND + extra


def cache_dir() -> Path:
    return artifacts.cache_dir("empc")


def artifact_path(spec: EmpcSpec) -> Path:
    return cache_dir() / spec.key() / "empc.npz"


@dataclass(slots=True)
class Evaluation:
    """One explicit-MPC answer: the control move (V) and whether an input was clamped onto the domain."""

    u_V: float
    clamped: bool


class Network:
    """One trained network, evaluated in numpy. Layers ``(W (out, in), b (out,))``, sigmoid hidden
    layers, a linear output; inputs normalised to [-1, 1] over ``lo..hi``; output times ``u_max``,
    clamped to ``+-u_max``."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], lo, hi, u_max_V: float):
        if len(layers) < 2:
            raise EmpcArtifactError(f"a network needs a hidden and an output layer, got {len(layers)} layers")
        self.lo = np.asarray(lo, dtype=float)
        self.hi = np.asarray(hi, dtype=float)
        self.u_max = float(u_max_V)
        scale = 2.0 / (self.hi - self.lo)
        shift = -1.0 - self.lo * scale
        # Fold: z = scale x + shift into layer 0; sigmoid(a) = (1 + tanh(a / 2)) / 2 into every layer.
        folded = []
        W0, b0 = (np.asarray(a, dtype=float) for a in layers[0])
        W, b = W0 * scale, b0 + W0 @ shift
        for Wn, bn in layers[1:]:
            Wn, bn = np.asarray(Wn, dtype=float), np.asarray(bn, dtype=float)
            folded.append((np.ascontiguousarray(0.5 * W), 0.5 * b))      # tanh(a / 2)
            # next layer sees s = 1/2 + t/2: W s + b = (W/2) t + (b + W 1 / 2)
            W, b = 0.5 * Wn, bn + 0.5 * Wn.sum(axis=1)
        self._hidden = folded
        self._w_out = np.ascontiguousarray(W[0] * self.u_max)
        self._b_out = float(b[0] * self.u_max)
        n_in = len(self.lo)
        # the first layer's bias rides on a constant 1 appended to the input: one call fewer
        W1, b1 = folded[0]
        self._W_in = np.ascontiguousarray(np.column_stack([W1, b1]))
        self._x = np.zeros(n_in + 1)
        self._x[n_in] = 1.0
        self._bounds = tuple(zip(range(n_in), map(float, self.lo), map(float, self.hi)))
        self._h0 = np.zeros(W1.shape[0])
        # the deeper layers with their buffers, paired once (not per call)
        self._deep = [(Wh, bh, np.zeros(Wh.shape[0])) for Wh, bh in folded[1:]]

    def __call__(self, x) -> Evaluation:
        """One input (a sequence of 5 floats, the order of INPUTS); nothing allocated but the result."""
        clamped = False
        xb = self._x
        for i, lo, hi in self._bounds:
            v = x[i]
            if v < lo:
                v, clamped = lo, True
            elif v > hi:
                v, clamped = hi, True
            elif v != v:
                v, clamped = 0.5 * (lo + hi), True
            xb[i] = v
        a = self._h0
        np.dot(self._W_in, xb, out=a)
        np.tanh(a, out=a)
        for Wh, bh, h in self._deep:
            np.dot(Wh, a, out=h)
            h += bh
            np.tanh(h, out=h)
            a = h
        u = float(self._w_out.dot(a)) + self._b_out
        if u > self.u_max:
            u = self.u_max
        elif u < -self.u_max:
            u = -self.u_max
        return Evaluation(u, clamped)

    def batch(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Many inputs (n, 5): the moves (n,) and which rows were clamped (n,) (off line use)."""
        X = np.asarray(X, dtype=float)
        Xc = np.clip(X, self.lo, self.hi)
        clamped = np.any(Xc != X, axis=1)
        a = Xc.T
        for Wh, bh in self._hidden:
            a = np.tanh(Wh @ a + bh[:, None])
        u = self._w_out @ a + self._b_out
        return np.clip(u, -self.u_max, self.u_max), clamped


class ExplicitMpc:
    """The artifact: a :class:`Network` per emphasis for one chosen network kind, and the meta."""

    def __init__(self, path: Path, network: str = "paper"):
        self.path = Path(path)
        try:
            with np.load(self.path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise EmpcArtifactError(f"no explicit MPC artifact at {self.path}") from None
        except Exception as e:                      # truncated, not a zip, ...
            raise EmpcArtifactError(f"{self.path} is not a readable explicit MPC artifact: {e}") from None
        try:
            self.meta = json.loads(str(arrays.pop("meta")))
        except (KeyError, ValueError) as e:
            raise EmpcArtifactError(f"{self.path}: no readable meta ({e})") from None
        if self.meta.get("format") != EMPC_FORMAT:
            raise EmpcArtifactError(f"{self.path}: format {self.meta.get('format')}, this code reads {EMPC_FORMAT}; "
                                    f"rebuild with {BUILD_COMMAND}")
        if list(self.meta.get("inputs", [])) != list(INPUTS):
            raise EmpcArtifactError(f"{self.path}: inputs {self.meta.get('inputs')}, expected {list(INPUTS)}")
        names = [n for n, _ in self.meta["networks"]]
        if network not in names:
            raise EmpcArtifactError(f"{self.path}: no network {network!r}; it has {', '.join(names)}")
        lo = [self.meta["domain"][n][0] for n in INPUTS]
        hi = [self.meta["domain"][n][1] for n in INPUTS]
        self.network = network
        self.nets: dict[str, Network] = {}
        for emph in EMPHASES:
            layers = []
            i = 0
            while f"{emph}/{network}/W{i}" in arrays:
                layers.append((arrays[f"{emph}/{network}/W{i}"], arrays[f"{emph}/{network}/b{i}"]))
                i += 1
            self.nets[emph] = Network(layers, lo, hi, self.meta["u_max_V"])

    @classmethod
    def for_spec(cls, spec: EmpcSpec, network: str = "paper") -> "ExplicitMpc":
        """The artifact built for ``spec``; a missing one is refused with the command that builds it."""
        path = artifact_path(spec)
        if not path.is_file():
            raise EmpcArtifactError(f"the explicit MPC for these settings is not built (no {path}); "
                                    f"build it with: {spec.command()}")
        e = cls(path, network)
        if e.meta.get("key") != spec.key():
            raise EmpcArtifactError(f"{path} was built for key {e.meta.get('key')}, not {spec.key()}; "
                                    f"rebuild with: {spec.command()}")
        return e

    def __call__(self, emphasis: str, x) -> Evaluation:
        return self.nets[emphasis](x)
