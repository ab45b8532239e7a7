"""Learned kinematic calibration of a cable-driven PSM (the paper's RNN, Hwang et al. 2020).

Hwang et al. calibrate the dVRK by recording commanded poses with the true tool poses a
tracker sees, and training a recurrent network on the recent command history, because the
cable error has hysteresis: where the tool really is depends on the path that led there.
We do the same, per arm:

1. History ``h``: the commanded tool path, resampled every ``SPACING_M`` (1 mm) of path
   length; the window is the last ``K_HIST`` samples plus the current point
   (:class:`CommandHistory`).
2. Model ``f``: a GRU over the window followed by the candidate command ``c``, with features
   relative to ``c`` and absolute in the workspace, predicting the error of the true pose at
   ``c``: position ``e_p`` (mm) and orientation ``rho`` (degrees, a rotation vector).
3. Data: random calibration motions (large moves, small servo-like steps, jumps) with the
   true pose observed (:func:`collect_calibration_data`).
4. Correction: to reach a desired pose ``p*`` command ``c`` with ``c + f(h, c) = p*``, solved
   by fixed-point iteration ``c <- p* - e_p(h, c)``; ``R_cmd = Rot(rho)^T R*``.
   :class:`CorrectedPSM` wraps an arm with it, so controllers command true poses and read
   the model's estimate of the true pose.

Training uses torch (imported inside the functions); inference is a numpy GRU (tens of
microseconds) so the hot path has no torch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import pickle
import re
from dataclasses import dataclass
from typing import Callable, ContextManager, Iterable, Iterator

import numpy as np

from core.geometry import Array, R_to_axis_angle, axis_angle_to_R, make_T, normalize
from core.robot import Bimanual, Jaw, MotionHandle, OperatingState, PoseStamped, PSM, check_pose

SPACING_M = 0.001  # history resampling step along the path
K_HIST = 8  # history samples in the window (covers the last 8 mm of path)
REL_SCALE_M = 0.005  # feature scale of positions relative to the candidate
ABS_SCALE_M = 0.05  # feature scale of positions relative to the workspace centre
HIDDEN = 32
# Calibration volume: a box about the wound centre in the base frame (the base axes are tilted
# ~45 deg from the world's), large enough for every needle interaction; outside it the
# correction extrapolates.
CAL_HALF_EXTENT_M = (0.05, 0.05, 0.04)
FORMAT = "stitch-kinematics-v1"
SHIPPED_WEIGHTS = "weights/kinematics.pt"  # package resource in ``core``


class CommandHistory:
    """The commanded path resampled every ``spacing`` metres of path length."""

    def __init__(self, p0: Array, spacing: float = SPACING_M, length: int = K_HIST) -> None:
        p0 = np.asarray(p0, float)
        self.spacing, self.length = spacing, length
        self._pts = np.tile(p0, (length, 1))
        self._end = p0.copy()
        self._since = 0.0  # path length from the last stored sample to _end

    @property
    def end(self) -> Array:
        return self._end.copy()

    def copy(self) -> "CommandHistory":
        h = CommandHistory(self._end, self.spacing, self.length)
        h._pts, h._since = self._pts.copy(), self._since
        return h

    def extend_to(self, p: Array) -> None:
        """Append the straight segment from the current end to ``p``."""
        p = np.asarray(p, float)
        seg = p - self._end
        L = float(np.linalg.norm(seg))
        if L == 0.0:
            return
        first = self.spacing - self._since  # distance along seg of the next sample
        n = int(np.floor((L - first) / self.spacing)) + 1 if L >= first else 0
        if n:
            s = first + self.spacing * np.arange(n)
            new = self._end + (s / L)[:, None] * seg
            self._pts = np.vstack([self._pts, new])[-self.length :]
            self._since = L - s[-1]
        else:
            self._since += L
        self._end = p.copy()

    def window(self) -> Array:
        """(K_HIST + 1, 3): the stored samples, oldest first, then the current end."""
        return np.vstack([self._pts, self._end])


def features(window: Array, c: Array, centre: Array) -> Array:
    """(K_HIST + 2, 6) GRU inputs: the history ``window`` then the candidate command ``c``.

    Each step is (position - current end) / REL_SCALE and (position - centre) / ABS_SCALE;
    only the last step depends on ``c``, so the GRU state after the window is computed once
    per history and each candidate costs one GRU step.
    """
    seq = np.vstack([window, c])
    end = window[-1]
    return np.hstack([(seq - end) / REL_SCALE_M, (seq - centre) / ABS_SCALE_M])


def pose_error(T_true: Array, T_cmd: Array) -> Array:
    """(6,) training target: position error in mm, orientation error vector in degrees."""
    axis, angle = R_to_axis_angle(T_true[:3, :3] @ T_cmd[:3, :3].T)
    return np.concatenate([(T_true[:3, 3] - T_cmd[:3, 3]) * 1000.0, np.degrees(axis * angle)])


@dataclass(frozen=True)
class KinematicCorrection:
    """One arm's trained model (numpy weights, torch GRU layout: gates r, z, n)."""

    arm: str
    centre: Array  # (3,) workspace centre in the base frame, metres
    W_ih: Array  # (3H, 6)
    W_hh: Array  # (3H, H)
    b_ih: Array
    b_hh: Array
    W_out: Array  # (6, H)
    b_out: Array
    meta: dict

    def _step(self, h: Array, gi: Array, gh: Array | None = None) -> Array:
        """One GRU step from state ``h`` with input projection ``gi = W_ih x + b_ih``."""
        H = h.shape[0]
        gh = self.W_hh @ h + self.b_hh if gh is None else gh
        rz = 0.5 + 0.5 * np.tanh(0.5 * (gi[: 2 * H] + gh[: 2 * H]))
        n = np.tanh(gi[2 * H :] + rz[:H] * gh[2 * H :])
        return n + rz[H:] * (h - n)

    def history_state(self, window: Array) -> "HistoryState":
        """Everything about the window the candidate step needs (computed once per history)."""
        end = window[-1]
        X = np.hstack([(window - end) / REL_SCALE_M, (window - self.centre) / ABS_SCALE_M])
        h = np.zeros(self.W_hh.shape[1])
        for gi in X @ self.W_ih.T + self.b_ih:
            h = self._step(h, gi)
        # the candidate's input projection is affine in c: W_ih x + b_ih = A c + g0
        W_rel, W_abs = self.W_ih[:, :3] / REL_SCALE_M, self.W_ih[:, 3:] / ABS_SCALE_M
        return HistoryState(
            h=h,
            gh=self.W_hh @ h + self.b_hh,
            A=W_rel + W_abs,
            g0=self.b_ih - W_rel @ end - W_abs @ self.centre,
        )

    def predict_from(self, s: "HistoryState", c: Array) -> Array:
        """(6,) predicted error at candidate ``c`` after the history summarised by ``s``."""
        return self.W_out @ self._step(s.h, s.A @ c + s.g0, s.gh) + self.b_out

    def predict(self, window: Array, c: Array) -> Array:
        """(6,) predicted error of the true pose at candidate ``c`` (mm, degrees)."""
        return self.predict_from(self.history_state(window), np.asarray(c, float))

    def command_for(
        self,
        window: Array,
        T_desired: Array,
        iterations: int = 3,
        state: "HistoryState | None" = None,
    ) -> Array:
        """The kinematic command that puts the true tool at ``T_desired`` (fixed point)."""
        s = self.history_state(window) if state is None else state
        p_star = T_desired[:3, 3]
        c = p_star
        for _ in range(iterations):
            e = self.predict_from(s, c)
            c = p_star - e[:3] * 1e-3
        return make_T(_rot(-np.radians(e[3:])) @ T_desired[:3, :3], c)

    def estimate_true(
        self, window: Array, T_kin: Array, state: "HistoryState | None" = None
    ) -> Array:
        """The model's estimate of the true pose when the kinematics say ``T_kin``."""
        s = self.history_state(window) if state is None else state
        e = self.predict_from(s, T_kin[:3, 3])
        return make_T(_rot(np.radians(e[3:])) @ T_kin[:3, :3], T_kin[:3, 3] + e[:3] * 1e-3)

    def to_state(self) -> dict:
        """Tensors-free description (numpy arrays and plain values) for saving."""
        return {
            "arm": self.arm,
            "centre": self.centre,
            "weight_ih_l0": self.W_ih,
            "weight_hh_l0": self.W_hh,
            "bias_ih_l0": self.b_ih,
            "bias_hh_l0": self.b_hh,
            "out.weight": self.W_out,
            "out.bias": self.b_out,
            "meta": dict(self.meta),
        }

    @staticmethod
    def from_state(state: dict) -> "KinematicCorrection":
        a = {k: np.asarray(v, dtype=float) for k, v in state.items() if k not in ("arm", "meta")}
        return KinematicCorrection(
            arm=str(state["arm"]),
            centre=a["centre"],
            W_ih=a["weight_ih_l0"],
            W_hh=a["weight_hh_l0"],
            b_ih=a["bias_ih_l0"],
            b_hh=a["bias_hh_l0"],
            W_out=a["out.weight"],
            b_out=a["out.bias"],
            meta=dict(state.get("meta", {})),
        )


@dataclass(frozen=True)
class HistoryState:
    """GRU state ``h`` after a history window, ``gh = W_hh h + b_hh``, and the candidate's
    input projection ``A c + g0``."""

    h: Array
    gh: Array
    A: Array
    g0: Array


def _rot(rotvec: Array) -> Array:
    """Rodrigues for a small rotation vector (scalar maths: this is on the hot path)."""
    x, y, z = (float(v) for v in rotvec)
    t = math.sqrt(x * x + y * y + z * z)
    if t < 1e-12:
        return np.eye(3)
    x, y, z = x / t, y / t, z / t
    c, s_ = math.cos(t), math.sin(t)
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s_, x * z * C + y * s_],
            [y * x * C + z * s_, c + y * y * C, y * z * C - x * s_],
            [z * x * C - y * s_, z * y * C + x * s_, c + z * z * C],
        ]
    )


# --------------------------------------------------------------------- the corrected arm
class CorrectedPSM:
    """A PSM whose poses are TRUE tool poses, through a learned correction (same protocol).

    ``move_cp`` / ``servo_cp`` take the desired true pose and command the inner arm with
    :meth:`KinematicCorrection.command_for`; ``measured_cp`` / ``setpoint_cp`` return the
    model's estimate of the true pose. Everything else is the inner arm's. The command
    history is this object's only state; pass ``guard`` (the simulator's lock) when several
    threads use the arm.
    """

    def __init__(
        self, inner: PSM, correction: KinematicCorrection, guard: ContextManager | None = None
    ) -> None:
        if correction.arm != inner.name:
            raise ValueError(f"correction for {correction.arm!r} given to arm {inner.name!r}")
        self.inner, self.correction = inner, correction
        self._guard = guard if guard is not None else contextlib.nullcontext()
        self._hist: CommandHistory | None = None
        self._window: Array | None = None
        self._state: HistoryState | None = None  # GRU summary of _window

    def _sync(self) -> tuple[Array, HistoryState, PoseStamped]:
        """Extend the history to the inner setpoint; the window and its (cached) GRU state."""
        sp = self.inner.setpoint_cp()
        if self._hist is None:
            self._hist = CommandHistory(sp.position)
        else:
            self._hist.extend_to(sp.position)
        window = self._hist.window()
        if self._window is None or not np.array_equal(window, self._window):
            self._window, self._state = window, self.correction.history_state(window)
        return self._window, self._state, sp

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def jaw(self) -> Jaw:
        return self.inner.jaw

    def measured_cp(self) -> PoseStamped:
        with self._guard:
            window, h, _ = self._sync()
            m = self.inner.measured_cp()
            return PoseStamped(self.correction.estimate_true(window, m.T, h), m.t_s)

    def setpoint_cp(self) -> PoseStamped:
        with self._guard:
            window, h, sp = self._sync()
            return PoseStamped(self.correction.estimate_true(window, sp.T, h), sp.t_s)

    def command_for(self, goal: Array) -> Array:
        """The kinematic command the inner arm gets for the desired true pose ``goal``."""
        T = np.asarray(goal, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return T  # the inner arm rejects it, with its message
        with self._guard:
            window, h, _ = self._sync()
            return self.correction.command_for(window, T, state=h)

    def move_cp(self, goal: Array) -> MotionHandle:
        with self._guard:
            return self.inner.move_cp(self.command_for(goal))

    def servo_cp(self, goal: Array) -> None:
        with self._guard:
            self.inner.servo_cp(self.command_for(goal))

    def hold(self) -> None:
        self.inner.hold()

    def operating_state(self) -> OperatingState:
        return self.inner.operating_state()

    def is_homed(self) -> bool:
        return self.inner.is_homed()

    def is_busy(self) -> bool:
        return self.inner.is_busy()

    def fault_reason(self) -> str | None:
        return self.inner.fault_reason()

    def state_command(self, cmd: str) -> None:
        self.inner.state_command(cmd)


def corrected_robot(
    robot: Bimanual,
    corrections: dict[str, KinematicCorrection],
    guard: ContextManager | None = None,
) -> Bimanual:
    """``robot`` with both arms wrapped in :class:`CorrectedPSM` (same registrations)."""
    return dataclasses.replace(
        robot,
        g1=CorrectedPSM(robot.g1, corrections["g1"], guard),
        g2=CorrectedPSM(robot.g2, corrections["g2"], guard),
    )


# --------------------------------------------------------------------- calibration data
@dataclass(frozen=True)
class CalibrationData:
    """``N`` samples: history windows (N, K+1, 3), commands (N, 3), errors (N, 6) mm/deg."""

    windows: Array
    commands: Array
    errors: Array

    def __len__(self) -> int:
        return len(self.commands)

    def inputs(self, centre: Array, history: bool = True) -> Array:
        """(N, K+2, 6) model inputs; ``history=False`` hides the path (a static model)."""
        W = self.windows if history else np.repeat(self.commands[:, None], self.windows.shape[1], 1)
        return np.stack([features(w, c, centre) for w, c in zip(W, self.commands)])


def calibration_goals(
    rng: np.random.Generator,
    n: int,
    T_start: Array,
    centre: Array,
    half_extent_m: tuple[float, float, float] = CAL_HALF_EXTENT_M,
    max_tilt_rad: float = np.radians(30.0),
) -> Iterator[Array]:
    """Random calibration motions about ``centre`` (base frame): a mix of long moves, short
    servo-like steps (0.3-2 mm) and jumps, with the tool tilted up to ``max_tilt`` from the
    start orientation. Step lengths are log-uniform so both regimes of the hysteresis show."""
    lo, hi = centre - np.asarray(half_extent_m), centre + np.asarray(half_extent_m)
    p = np.clip(T_start[:3, 3], lo, hi)
    R0 = T_start[:3, :3]
    R = R0
    for _ in range(n):
        u = rng.random()
        if u < 0.15:
            p = rng.uniform(lo, hi)
        else:
            d = normalize(rng.normal(size=3))
            step = np.exp(rng.uniform(np.log(0.0003), np.log(0.03)))
            q = p + d * step
            q = np.where(q > hi, 2 * hi - q, q)
            p = np.clip(np.where(q < lo, 2 * lo - q, q), lo, hi)
        if rng.random() < 0.3:
            tilt = rng.uniform(0, max_tilt_rad)
            axis = normalize(np.array([*rng.normal(size=2), 0.0]))
            R = R0 @ axis_angle_to_R(axis, tilt) @ axis_angle_to_R([0, 0, 1], rng.uniform(-0.5, 0.5))
        yield make_T(R, p)


def collect_calibration_data(
    arm: PSM,
    observe_true: Callable[[], Array],
    goals: Iterable[Array],
    progress: Callable[[int], None] | None = None,
) -> CalibrationData:
    """Drive ``arm`` (raw, uncorrected) through ``goals`` with ``move_cp``; after each move
    record the history window before it, the command and the observed true pose's error.

    ``observe_true()`` returns the tool's true 4x4 pose in the base frame: a tracker on a real
    arm, the simulator's truth plus tracker noise in simulation.
    """
    hist = CommandHistory(arm.setpoint_cp().position)
    W, C, E = [], [], []
    for goal in goals:
        goal = check_pose(goal)
        window = hist.window()
        if not arm.move_cp(goal).wait():
            raise RuntimeError(f"{arm.name}: calibration move did not reach its goal")
        T_cmd = arm.measured_cp().T
        W.append(window)
        C.append(T_cmd[:3, 3])
        E.append(pose_error(observe_true(), T_cmd))
        hist.extend_to(T_cmd[:3, 3])
        if progress is not None:
            progress(1)
    return CalibrationData(np.array(W), np.array(C), np.array(E))


# --------------------------------------------------------------------- training (torch)
def train_correction(
    arm: str,
    data: CalibrationData,
    centre: Array,
    seed: int,
    epochs: int = 60,
    batch: int = 256,
    lr: float = 3e-3,
    history: bool = True,
    progress: Callable[[int, float], None] | None = None,
) -> KinematicCorrection:
    """Fit the GRU to ``data`` (MSE on mm / degrees) with Adam and a cosine schedule."""
    import torch

    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    X = torch.tensor(data.inputs(centre, history), dtype=torch.float32)
    Y = torch.tensor(data.errors, dtype=torch.float32)
    gru = torch.nn.GRU(X.shape[2], HIDDEN, batch_first=True)
    out = torch.nn.Linear(HIDDEN, Y.shape[1])
    params = list(gru.parameters()) + list(out.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    steps = epochs * max(1, -(-len(X) // batch))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    for epoch in range(epochs):
        perm = torch.randperm(len(X), generator=gen)
        total = 0.0
        for i in range(0, len(X), batch):
            idx = perm[i : i + batch]
            _, h = gru(X[idx])
            loss = torch.mean((out(h[-1]) - Y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
        if progress is not None:
            progress(epoch, total / len(X))
    sd = {k: v.detach().numpy().astype(float) for k, v in gru.state_dict().items()}
    return KinematicCorrection(
        arm=arm,
        centre=np.asarray(centre, float),
        W_ih=sd["weight_ih_l0"],
        W_hh=sd["weight_hh_l0"],
        b_ih=sd["bias_ih_l0"],
        b_hh=sd["bias_hh_l0"],
        W_out=out.weight.detach().numpy().astype(float),
        b_out=out.bias.detach().numpy().astype(float),
        meta={"seed": seed, "epochs": epochs, "samples": len(X), "history": history},
    )


def save_corrections(corrections: dict[str, KinematicCorrection], meta: dict) -> bytes:
    """Serialise corrections to the ``.pt`` bytes the console writes to disk."""
    import torch

    arms = {}
    for name, c in corrections.items():
        arms[name] = {
            k: (torch.tensor(v, dtype=torch.float32) if isinstance(v, np.ndarray) else v)
            for k, v in c.to_state().items()
        }
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "arms": arms, "meta": dict(meta)}, buf)
    return buf.getvalue()


def load_corrections(data: bytes) -> dict[str, KinematicCorrection]:
    """Corrections (one per arm) from the bytes of a ``.pt`` weights file.

    ``console.weights.read_shipped_kinematics()`` gives the shipped weights' bytes (core
    reads no files). A damaged or foreign file raises ValueError with a one-line reason.
    """
    import torch

    try:
        blob = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several kinds for a damaged or foreign file
        raise ValueError(f"not a {FORMAT} weights file ({_load_failure(exc)})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"not a {FORMAT} weights file")
    try:
        out = {}
        for name, state in blob["arms"].items():
            state = {k: (v.numpy() if hasattr(v, "numpy") else v) for k, v in state.items()}
            out[name] = KinematicCorrection.from_state(state)
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"damaged {FORMAT} weights file ({type(exc).__name__}: {exc})") from None
    return out


def _load_failure(exc: Exception) -> str:
    """One line saying why torch could not read the bytes.

    torch's own text runs over several lines and suggests ``weights_only=False``, which
    would run arbitrary code from the file: never the advice to pass on.
    """
    if isinstance(exc, pickle.UnpicklingError):
        return "damaged, or holds more than tensors and plain data"
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    first = re.sub(r"\x1b\[[0-9;]*m", "", lines[0]) if lines else ""
    first = first if len(first) <= 120 else first[:117] + "..."
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__
