"""The inference engine: uint8 RGB frames in, metric depth and relative camera motion out.

One `Engine` holds a DepthNet and a PoseNet prepared for one backend (`monopcc.inference.backends`) and
one network input size:

    prepare  (resize with OpenCV into a preallocated buffer, one tensor conversion to [0, 1])
    → DepthNet on the current frame → scale-0 disparity → metric depth at the requested output size
    → PoseNet on (previous, current), where the previous frame's prepared tensor is kept, not redone.

Every backend but fp32 is checked against fp32 eager when built (`Engine.check_parity`), and refused when
its depth departs by more than 1 % Abs Rel. Backend "auto" on a CPU races the candidates of
`backends.race_candidates` at start-up (`Race`): each is parity-checked, then all are timed in interleaved
rounds for about `RACE_SECONDS`, and the one with the fastest frame of those that passed is taken (on a shared
machine the fastest frame is the closest to the uncontended cost). The result is kept per CPU, model,
input size and library versions in the cache folder (`monopcc.inference.cache`): the next start reads it.
A lossy backend (`Backend.audited_against`: int8), whose start-up check sees only textures, is audited on the
real frames as well (`Audit`): the first `AUDIT_FIRST_FRAMES`, then one in `AUDIT_EVERY`, are also run on its
precise twin, and where the mean Abs Rel of the last `AUDIT_FIRST_FRAMES` audited frames passes the bound the
engine goes on with the twin.
"""
from __future__ import annotations

import copy
import importlib.metadata
import json
import logging
import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from monopcc.geometry import disp_to_depth, saturated_shares, transformation_from_parameters
from monopcc.inference.backends import (STRATEGIES, BackendRejected, fold_batch_norm_in_place, race_candidates,
                                        resolve_backend, resolve_device)
from monopcc.inference.cache import cpu_fingerprint, digest, user_cache_dir, weights_digest, write_atomically
from monopcc.inference.heads import DepthHead, PoseHead
from monopcc.inference.textures import warmup_frames

DEPTH_UNIT_METRES = {"m": 1.0, "mm": 1e-3}
PARITY_MAX_ABS_REL = 0.01
RACE_SECONDS = 3.0  # timed rounds of the `auto` race, after building and parity
RACE_ROUNDS = (3, 30)  # at least, at most
RACE_VERSION = 2  # part of a race's cache key: raise it when the racing or a racer's settings change
AUDIT_FIRST_FRAMES = 8  # a lossy backend's first real frames, each also run on its precise twin
AUDIT_EVERY = 100  # then one frame in this many (about 1 % more network time with openvino-int8)

log = logging.getLogger(__name__)


class NonFiniteOutput(RuntimeError):
    """A network produced NaN or infinite values for this frame."""

def abs_rel(prediction: np.ndarray, reference: np.ndarray) -> float:
    """Mean |prediction − reference| / reference over pixels where both are finite and reference > 0."""
    valid = np.isfinite(prediction) & np.isfinite(reference) & (reference > 0)
    if not valid.any():
        return math.inf
    return float(np.mean(np.abs(prediction[valid] - reference[valid]) / reference[valid]))


@dataclass
class Parity:
    """How far a backend's depth is from fp32 eager over some frames (metres; Abs Rel is a fraction)."""

    backend: str
    max_abs_diff: float
    median_abs_diff: float
    abs_rel: float

    @property
    def accepted(self) -> bool:
        return self.abs_rel <= PARITY_MAX_ABS_REL

    def __str__(self) -> str:
        return (f"{self.backend} vs fp32: max |Δdepth| {self.max_abs_diff:.2e} m, median {self.median_abs_diff:.2e} m, "
                f"Abs Rel {self.abs_rel:.2e} ({'accepted' if self.accepted else 'refused'})")


def parity(engine: "Engine", reference: "Engine", frames) -> Parity:
    """Run both engines on the same uint8 RGB frames (in order) and compare the depth maps."""
    diffs, rels = [], []
    engine.reset()
    reference.reset()
    for frame in frames:
        got = engine.infer(frame, pose=False).depth
        want = reference.infer(frame, pose=False).depth
        valid = np.isfinite(got) & np.isfinite(want)
        diffs.append(np.abs(got[valid] - want[valid]))
        rels.append(abs_rel(got, want))
    engine.reset()
    reference.reset()
    diffs = np.concatenate(diffs) if diffs else np.array([math.inf])
    return Parity(engine.backend, float(diffs.max()), float(np.median(diffs)), float(np.mean(rels)))


@dataclass
class Audit:
    """A lossy backend's depth against its precise twin's on real frames: the Abs Rel of each of the last
    `AUDIT_FIRST_FRAMES` audited frames, how many were audited, and the backend taken if it was refused."""

    backend: str
    against: str
    abs_rels: deque = field(default_factory=lambda: deque(maxlen=AUDIT_FIRST_FRAMES))
    frames: int = 0
    fell_back_to: str | None = None

    @property
    def abs_rel(self) -> float:
        return float(np.mean(self.abs_rels)) if self.abs_rels else math.nan

    @property
    def decided(self) -> bool:
        return len(self.abs_rels) == self.abs_rels.maxlen

    @property
    def accepted(self) -> bool:
        return self.abs_rel <= PARITY_MAX_ABS_REL if self.decided else True

    def add(self, abs_rel_of_frame: float) -> None:
        self.abs_rels.append(abs_rel_of_frame)
        self.frames += 1

    def __str__(self) -> str:
        if not self.abs_rels:
            return f"{self.backend} audit against {self.against}: no real frame yet"
        verdict = ("refused: fell back to " + self.fell_back_to if self.fell_back_to else
                   "accepted" if self.decided else "deciding")
        return (f"{self.backend} audit against {self.against} on real frames: Abs Rel {self.abs_rel:.2e} over the "
                f"last {len(self.abs_rels)} of {self.frames} audited ({verdict})")


@dataclass
class Race:
    """What backend "auto" measured at start-up: the fastest frame in ms (`Engine.infer` with depth and pose)
    of each candidate that passed parity, why each other one was refused, the choice (the fastest of them),
    the seconds the race took, and whether it was read from the cache instead of run."""

    choice: str
    milliseconds: dict[str, float]
    refused: dict[str, str]
    seconds: float
    cached: bool = False

    def __str__(self) -> str:
        timings = ", ".join(f"{name} {ms:.1f}" for name, ms in sorted(self.milliseconds.items(), key=lambda i: i[1]))
        refused = "".join(f"; {name} refused: {why}" for name, why in self.refused.items())
        source = "read from the cache" if self.cached else f"raced in {self.seconds:.1f} s"
        return f"auto chose {self.choice} (fastest frame: {timings} ms{refused}; {source})"


def _read_race(path: Path, candidates: tuple[str, ...]) -> Race | None:
    """The race cached at `path`, or None when there is none or it does not fit `candidates`."""
    try:
        data = json.loads(path.read_text())
        race = Race(str(data["choice"]), {str(k): float(v) for k, v in data["milliseconds"].items()},
                    {str(k): str(v) for k, v in data["refused"].items()}, float(data["seconds"]), cached=True)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):  # absent, unreadable or not a race
        return None
    return race if race.choice in candidates + ("fp32",) else None


def _versions() -> str:
    """The versions of the runtimes a timing depends on, those installed."""
    found = []
    for package in ("torch", "onnxruntime", "openvino"):
        try:
            found.append(f"{package} {importlib.metadata.version(package)}")
        except importlib.metadata.PackageNotFoundError:
            pass
    return ", ".join(found)


@dataclass
class Prediction:
    """One frame's result.

    depth: (H_out, W_out) float32 metres, NaN where invalid. T_prev_to_curr: (4, 4) float64 mapping points
    in the previous frame's camera into the current one's, None for the first frame (or `pose=False`).
    timings: seconds per stage: prepare, depth_forward, pose_forward, postprocess, audit (the twin's depth on
    a frame a lossy backend's `Audit` takes, else 0). range_saturation: the
    shares of the network's depth at the near and the far limit of its range (`saturated_shares`).
    """

    depth: np.ndarray
    T_prev_to_curr: np.ndarray | None
    timings: dict = field(default_factory=dict)
    range_saturation: tuple = (0.0, 0.0)

    @property
    def overhead(self) -> float:
        """Seconds spent outside the two network forwards."""
        return self.timings["prepare"] + self.timings["postprocess"]

    @property
    def forward(self) -> float:
        """Seconds in the two network forwards, depth and pose."""
        return self.timings["depth_forward"] + self.timings["pose_forward"]


class Engine:
    """DepthNet + PoseNet on one backend at one network input size; see the module docstring.

    depth_net, pose_net: the networks (copied, never modified). input_height/width: network input size
    (multiples of 32). Depth in metres = depth from `disp_to_depth(disp, min_depth, max_depth)` ×
    `metric_scale` (model units) × the unit's metres (`depth_unit` "m" or "mm"). device: "cpu", "cuda[:N]"
    or "auto" (`resolve_device`). `startup_seconds`: building, compiling and warming up, parity excluded.
    cache_dir: where ONNX exports, compiled models and `auto`'s races are kept (default
    `monopcc.inference.cache.user_cache_dir()`). `race`: what `auto` measured (a `Race`), else None.
    `check_parity`: False skips the start-up check and the audit. `audit`: a lossy backend's `Audit`, else None.
    """

    def __init__(self, depth_net: nn.Module, pose_net: nn.Module, *, input_height: int, input_width: int,
                 min_depth: float, max_depth: float, metric_scale: float = 1.0, depth_unit: str = "m",
                 backend: str = "auto", device: str = "cpu", cuda_dtype: torch.dtype = torch.float16,
                 warmup: int = 2, check_parity: bool = True, cache_dir: str | Path | None = None):
        if input_height <= 0 or input_width <= 0 or input_height % 32 or input_width % 32:
            raise ValueError(f"network input size must be positive multiples of 32, got {input_height}×{input_width}")
        if depth_unit not in DEPTH_UNIT_METRES:
            raise ValueError(f"depth_unit must be one of {sorted(DEPTH_UNIT_METRES)}, got {depth_unit!r}")
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.requested = backend
        device = resolve_device(device)
        self.height, self.width = int(input_height), int(input_width)
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.metres_per_depth = float(metric_scale) * DEPTH_UNIT_METRES[depth_unit]
        self._source_nets = (depth_net, pose_net)
        self._settings = dict(input_height=input_height, input_width=input_width, min_depth=min_depth,
                              max_depth=max_depth, metric_scale=metric_scale, depth_unit=depth_unit)
        self._cuda_dtype = cuda_dtype
        self._cache_dir = Path(cache_dir) if cache_dir is not None else user_cache_dir()
        self._frames_for_checks = warmup_frames(self.height, self.width, count=max(warmup, 2))
        self._warmup = warmup
        self.race = None
        self.audit, self._twin_heads, self._real_frames = None, None, 0
        if backend == "auto" and len(candidates := race_candidates(device)) > 1:
            self.race = self._race(candidates)
            log.info("%s", self.race)
        self._start(self.race.choice if self.race else resolve_backend(backend, device), device)
        self.parity = self.check_parity() if check_parity and self.backend != "fp32" else None
        if check_parity and (twin := self.strategy.audited_against) is not None:
            self.audit = Audit(self.backend, twin)
            self._twin_heads = self._build(STRATEGIES[twin])

    def _start(self, backend: str, device: str) -> None:
        """Build the heads for `backend`, allocate the frame buffers and warm up (timed as start-up)."""
        started = time.perf_counter()
        self.backend = backend
        self.strategy = STRATEGIES[backend]
        self.device = torch.device(device if self.strategy.on_gpu else "cpu")
        self.dtype = self.strategy.dtype(self._cuda_dtype)
        self.memory_format = self.strategy.layout
        self._allocate()
        self._depth, self._pose = self._build()
        try:
            for frame in self._frames_for_checks[:self._warmup]:
                self.infer(frame)
        except NonFiniteOutput as error:
            log.warning("warm-up: %s; frames giving NaN will be refused", error)
        self.reset()
        self.startup_seconds = time.perf_counter() - started
        log.info("inference backend %s (asked for %s) on %s, %d×%d, start-up %.2f s", self.backend, self.requested,
                 self.device, self.height, self.width, self.startup_seconds)

    def check_parity(self) -> Parity:
        """Compare this engine's depth with fp32 eager's on the warm-up frames. A departure above
        `PARITY_MAX_ABS_REL` raises `BackendRejected`, or with backend "auto" falls back to fp32 eager."""
        report = parity(self, self._reference(), self._frames_for_checks)
        log.info("%s", report)
        if not report.accepted:
            if self.requested != "auto":
                raise BackendRejected(f"{report}: more than {PARITY_MAX_ABS_REL:.0%} Abs Rel")
            log.warning("%s: falling back to fp32 eager", report)
            self._start("fp32", "cpu")
        return report

    def _reference(self) -> "Engine":
        """fp32 eager on the same networks and settings: what parity is measured against."""
        return Engine(*self._source_nets, **self._settings, backend="fp32", warmup=0, check_parity=False)

    def _race(self, candidates: tuple[str, ...]) -> Race:
        """Build and parity-check each candidate, time those that pass in interleaved rounds, take the fastest
        (fp32 eager if none passes); read from the cache folder when this race was run before."""
        key = digest(cpu_fingerprint(), weights_digest(*self._source_nets), f"{self.height}x{self.width}",
                     ",".join(candidates), f"{torch.get_num_threads()} threads", _versions(), str(RACE_VERSION))
        path = self._cache_dir / f"auto-{key}.json"
        if (cached := _read_race(path, candidates)) is not None:
            return cached
        started = time.perf_counter()
        reference, engines, refused = self._reference(), {}, {}
        for name in candidates:
            try:
                engine = Engine(*self._source_nets, **self._settings, backend=name, warmup=1, check_parity=False,
                                cache_dir=self._cache_dir)
                report = parity(engine, reference, self._frames_for_checks)
            except Exception as error:  # a candidate that cannot be built or run here is refused, with the reason
                refused[name] = f"{type(error).__name__}: {error}"
                continue
            if report.accepted:
                engines[name] = engine
                engine.infer(self._frames_for_checks[0])  # the next frames have a previous one: pose runs
            else:
                refused[name] = str(report)
        names, times = list(engines), {name: [] for name in engines}
        timed_from = time.perf_counter()
        for i in range(RACE_ROUNDS[1] if names else 0):
            if i >= RACE_ROUNDS[0] and time.perf_counter() - timed_from > RACE_SECONDS:
                break
            frame = self._frames_for_checks[i % len(self._frames_for_checks)]
            for name in names[i % len(names):] + names[:i % len(names)]:  # each goes first in turn
                begun = time.perf_counter()
                engines[name].infer(frame)
                times[name].append(time.perf_counter() - begun)
        milliseconds = {name: round(1e3 * min(t), 2) for name, t in times.items()}
        race = Race(min(milliseconds, key=milliseconds.get) if milliseconds else "fp32", milliseconds, refused,
                    round(time.perf_counter() - started, 2))
        payload = json.dumps({k: v for k, v in asdict(race).items() if k != "cached"}, indent=1).encode()
        write_atomically(path, lambda f: f.write(payload))
        return race

    @classmethod
    def from_model(cls, model, **kwargs) -> "Engine":
        """An engine for a `monopcc.inference.model_file.LoadedModel` (or anything with the same fields)."""
        settings = dict(input_height=model.input_height, input_width=model.input_width,
                        min_depth=model.min_depth, max_depth=model.max_depth, metric_scale=model.metric_scale,
                        depth_unit=model.depth_unit)
        settings.update(kwargs)
        return cls(model.depth_net, model.pose_net, **settings)

    # ------------------------------------------------------------------------------------------- building
    def _build(self, strategy=None) -> tuple:
        """(depth head, pose head) as the strategy (default the engine's) runs them: copied, folded, cast, laid
        out, built."""
        strategy = strategy or self.strategy
        heads = []
        for wrap, net, example in zip((DepthHead, PoseHead), self._source_nets, (self._frames[0], self._pair)):
            head = wrap(copy.deepcopy(net).float().eval())
            if strategy.fold:
                head = fold_batch_norm_in_place(head)
            head = head.to(self.device, self.dtype).to(memory_format=self.memory_format)
            heads.append(strategy.build(head, torch.rand_like(example), self._cache_dir))
        return tuple(heads)

    def _allocate(self) -> None:
        """The per-frame buffers, made once: resized uint8 frame, two prepared frames, the pose pair."""
        h, w = self.height, self.width
        pin = self.device.type == "cuda"
        self._resized_tensor = torch.empty((h, w, 3), dtype=torch.uint8, pin_memory=pin)
        self._resized = self._resized_tensor.numpy()
        self._resized_device = (torch.empty((h, w, 3), dtype=torch.uint8, device=self.device) if pin
                                else self._resized_tensor)
        self._frames = [torch.empty((1, 3, h, w), dtype=self.dtype, device=self.device)
                        .contiguous(memory_format=self.memory_format) for _ in range(2)]
        self._pair = torch.empty((1, 6, h, w), dtype=self.dtype, device=self.device
                                 ).contiguous(memory_format=self.memory_format)
        self._current = 0
        self._has_previous = False
        self._host_disp = torch.empty((h, w), dtype=torch.float32, pin_memory=pin)

    def reset(self) -> None:
        """Forget the previous frame: the next `infer` gives no pose (a new sequence starts)."""
        self._has_previous = False

    # ----------------------------------------------------------------------------------------- per frame
    def prepare(self, rgb: np.ndarray) -> torch.Tensor:
        """uint8 RGB (H, W, 3) → the next prepared frame (1,3,h,w) in [0, 1], in the engine's dtype/layout."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"engine needs (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
        if rgb.shape[:2] == (self.height, self.width):
            np.copyto(self._resized, rgb)
        else:
            interpolation = cv2.INTER_AREA if rgb.shape[0] > self.height else cv2.INTER_LINEAR
            cv2.resize(rgb, (self.width, self.height), dst=self._resized, interpolation=interpolation)
        if self._resized_device is not self._resized_tensor:
            self._resized_device.copy_(self._resized_tensor, non_blocking=True)
        self._current ^= 1
        frame = self._frames[self._current]
        # (H,W,3) viewed as (1,3,H,W) is already NHWC in memory: one fused convert-and-scale pass
        torch.mul(self._resized_device.permute(2, 0, 1).unsqueeze(0), 1.0 / 255.0, out=frame)
        return frame

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @torch.inference_mode()
    def infer(self, rgb: np.ndarray, output_size: tuple[int, int] | None = None, pose: bool = True) -> Prediction:
        """One frame: uint8 RGB (H, W, 3) → `Prediction` with depth at `output_size` (height, width;
        default the input's size) and, from the second frame on, T_prev_to_curr.

        Raises `NonFiniteOutput` (and keeps the previous frame) when a network gives NaN or inf.
        """
        out_h, out_w = output_size if output_size is not None else rgb.shape[:2]
        if out_h <= 0 or out_w <= 0:
            raise ValueError(f"output size must be positive, got {out_h}×{out_w}")
        timings = {}
        t0 = time.perf_counter()
        frame = self.prepare(rgb)
        self._sync()
        t1 = time.perf_counter()
        disp = self._depth(frame)
        self._sync()
        t2 = time.perf_counter()
        T = None
        if pose and self._has_previous:
            self._pair[:, :3].copy_(self._frames[self._current ^ 1])
            self._pair[:, 3:].copy_(frame)
            axisangle, translation = self._pose(self._pair)
            T = transformation_from_parameters(axisangle.float(), translation.float())[0]
            T = T.to(torch.float64).cpu().numpy()
        self._sync()
        t3 = time.perf_counter()
        depth, saturation = self._metric_depth(disp, out_h, out_w)
        if not np.isfinite(depth).all() or (T is not None and not np.isfinite(T).all()):
            self._current ^= 1  # keep the last good frame as the previous one
            raise NonFiniteOutput("the model produced NaN or infinite " + ("depth" if not np.isfinite(depth).all()
                                                                           else "pose") + " for this frame")
        self._has_previous = True
        t4 = time.perf_counter()
        audited = self._twin_heads is not None and self._audit_frame(frame, depth)
        timings.update(prepare=t1 - t0, depth_forward=t2 - t1, pose_forward=t3 - t2, postprocess=t4 - t3,
                       audit=time.perf_counter() - t4 if audited else 0.0)
        return Prediction(depth, T, timings, saturation)

    def _audit_frame(self, frame: torch.Tensor, depth: np.ndarray) -> bool:
        """Add this real frame (prepared (1,3,h,w); its depth (H_out, W_out)) to the audit when it is one of the
        first `AUDIT_FIRST_FRAMES` or one in `AUDIT_EVERY`; where the audit refuses, go on with the twin.
        Returns whether the frame was audited."""
        index, self._real_frames = self._real_frames, self._real_frames + 1
        if index >= AUDIT_FIRST_FRAMES and index % AUDIT_EVERY:
            return False
        reference, _ = self._metric_depth(self._twin_heads[0](frame), *depth.shape)
        self.audit.add(abs_rel(depth, reference))
        if not self.audit.accepted:
            twin = self.audit.fell_back_to = self.audit.against
            log.warning("%s", self.audit)
            self.backend, self.strategy = twin, STRATEGIES[twin]
            (self._depth, self._pose), self._twin_heads = self._twin_heads, None
        return True

    def _metric_depth(self, disp, out_h: int, out_w: int) -> tuple[np.ndarray, tuple]:
        """(1,1,h,w) sigmoid disparity → (out_h, out_w) float32 metres, resized as disparity (as evaluation does),
        and the network depth's shares at its range's limits."""
        scaled_disp, _ = disp_to_depth(disp[0, 0].float(), self.min_depth, self.max_depth)
        self._host_disp.copy_(scaled_disp, non_blocking=True)
        self._sync()
        small = self._host_disp.numpy()
        resized = small if (out_h, out_w) == small.shape else cv2.resize(small, (out_w, out_h),
                                                                         interpolation=cv2.INTER_LINEAR)
        depth = np.empty((out_h, out_w), np.float32)
        np.divide(np.float32(self.metres_per_depth), resized, out=depth)
        return depth, saturated_shares(1 / small, self.min_depth, self.max_depth)
