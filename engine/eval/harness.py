"""``semmap eval``: drive the robot through generated buildings, map with every method, score.

Per building (one seed): generate the world, plan the patrol, render each frame (320x240 by default:
the registrar works on the same objects at either resolution and rendering is 4x cheaper), corrupt
depth, detect with the oracle (ground-truth masks through the detector noise model), look the camera
pose up in a TF buffer **at the image stamp** from the noisy TF chain, extract observations once, and
feed them to every method. Ground truth counts the objects the noise-free oracle would have
detected in at least ``min_gt_frames`` frames: an object the patrol never sees cannot be mapped.
"""

from __future__ import annotations

import copy
import hashlib
import heapq
import itertools
import os
import re
import resource
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.classes import CLASSES
from engine.detect.onnx_detector import load_detector, resolve_model_path
from engine.detect.slicing import Slicing
from engine.detections import Detections
from engine.errors import InputError
from engine.eval.cache import CACHE_CONF, DetectionCache, FrameCache, ensure_cache_dir
from engine.eval.methods import METHODS, Method, SemmapMethod, make_method
from engine.eval.metrics import error_causes, explain_errors, pool, public, score, score_by_class
from engine.observation import Observation, WeakDetection, extract_observations, weak_detections
from engine.registration import RegistrarConfig, View
from engine.registration.config import WEAK_CONF, per_class_confirm, uniform_config
from engine.registration.doorways import Doorways
from engine.sim.noise import noise_preset, oracle_detect
from engine.sim.robot import RobotConfig
from engine.sim.run import SimFrame, SimRun, TFEdge, make_run
from engine.sim.sequence import load_meta, replay, sequence_meta
from engine.sim.world import World, generate_world
from engine.tf import TransformBuffer
from engine.transforms import F64


@dataclass(frozen=True)
class Variant:
    """semmap with other settings on the same frames and detections (``--sweep-*``): threshold, confirmation
    rule, gate, doors' and benches' minimum length, door placement at doorways, negative-evidence directions and
    weak evidence."""

    conf: float | None = None
    """Detections below this score are dropped before mapping (None: the run's ``conf``)."""
    confirm: tuple[int, int] | None = None
    """(N, M) for every class: confirmed once matched in N of the last M frames (None: the defaults)."""
    gate_m: float | None = None
    """Association gate for every class, metres (None: the defaults)."""
    door_min_m: float | None = None
    """Doors' ``min_length_m``, metres: confirmed only once this long (None: the default)."""
    bench_min_m: float | None = None
    """Benches' ``min_length_m``, metres (None: the default)."""
    doorways: bool | None = None
    """Doors placed at the occupancy map's doorways (None: as the run, ``EvalConfig.doorways``)."""
    miss_view_cos: float | None = None
    """``RegistrarConfig.miss_view_cos`` (None: the default)."""
    weak_conf: float | None = None
    """Detections from this score up to their class's threshold are semmap's weak evidence (None: the run's
    ``weak_conf``; 1: none)."""
    policy: tuple[tuple[str, str, float], ...] = ()
    """(class, :class:`ClassPolicy` field, value) changes, e.g. ``(("rubbish_bin", "max_length_m", 0.6),)``; class
    ``all``: every class; class ``""``: a :class:`RegistrarConfig` field, e.g.
    ``("", "class_conflict_overlap", 0.5)``."""

    @property
    def name(self) -> str:
        parts = (
            ([f"c{self.conf:g}"] if self.conf is not None else [])
            + ([f"{self.confirm[0]}of{self.confirm[1]}"] if self.confirm is not None else [])
            + ([f"g{self.gate_m:g}"] if self.gate_m is not None else [])
            + ([f"dmin{self.door_min_m:g}"] if self.door_min_m is not None else [])
            + ([f"bmin{self.bench_min_m:g}"] if self.bench_min_m is not None else [])
            + ([] if self.doorways is None else ["doorways" if self.doorways else "nodoorways"])
            + ([f"mv{self.miss_view_cos:g}"] if self.miss_view_cos is not None else [])
            + ([f"w{self.weak_conf:g}"] if self.weak_conf is not None else [])
            + [f"{c}.{f}={v:g}" if c else f"{f}={v:g}" for c, f, v in self.policy]
        )
        return "semmap@" + ("/".join(parts) or "default")

    @classmethod
    def from_name(cls, name: str) -> Variant:
        """The inverse of :attr:`name` (``semmap@c0.55/3of5``, ``semmap@default``); InputError otherwise."""
        head, _, rest = name.partition("@")
        fields: dict[str, Any] = {}
        try:
            if head != "semmap" or not rest:
                raise ValueError(name)
            for part in rest.split("/"):
                rule = re.fullmatch(r"(\d+)of(\d+)", part)
                change = re.fullmatch(r"([a-z_]+\.)?([a-z_]+)=(.+)", part)
                if change:
                    fields["policy"] = (*fields.get("policy", ()), parse_policy_change(part)[0])
                elif rule:
                    fields["confirm"] = (int(rule[1]), int(rule[2]))
                elif part in ("doorways", "nodoorways"):
                    fields["doorways"] = part == "doorways"
                elif part.startswith("w"):
                    fields["weak_conf"] = float(part[1:])
                elif part.startswith("mv"):
                    fields["miss_view_cos"] = float(part[2:])
                elif part.startswith("dmin"):
                    fields["door_min_m"] = float(part[4:])
                elif part.startswith("bmin"):
                    fields["bench_min_m"] = float(part[4:])
                elif part.startswith("c"):
                    fields["conf"] = float(part[1:])
                elif part.startswith("g"):
                    fields["gate_m"] = float(part[1:])
                elif part != "default":
                    raise ValueError(part)
        except ValueError:
            raise InputError(f"not a semmap sweep variant: {name!r}") from None
        return cls(**fields)

    def registrar_config(self, base: RegistrarConfig | None = None) -> RegistrarConfig | None:
        """The run's registrar settings (``base``, e.g. from ``--confirm``) with this variant's changes."""
        cfg = uniform_config(self.confirm, self.gate_m, base)
        if self.door_min_m is not None:
            cfg = (cfg or RegistrarConfig()).with_policy("door", min_length_m=self.door_min_m)
        if self.bench_min_m is not None:
            cfg = (cfg or RegistrarConfig()).with_policy("bench", min_length_m=self.bench_min_m)
        if self.miss_view_cos is not None:
            cfg = replace(cfg or RegistrarConfig(), miss_view_cos=self.miss_view_cos)
        for class_name, name, value in self.policy:
            cfg = _changed(cfg or RegistrarConfig(), class_name, name, value)
        return cfg


POLICY_FIELDS = (
    "gate_m", "max_length_m", "depth_prior_m", "min_length_m", "confirm_total", "apart_m", "max_bottom_m", "min_top_m",
    "max_wall_m",
)  # fmt: skip
"""The :class:`ClassPolicy` fields ``--sweep-policy`` may change (confirmation rules have ``--sweep-confirm``)."""
REGISTRAR_FIELDS = (
    "class_conflict_overlap", "class_conflict_ratio", "merge_overlap", "miss_logodds", "retire_logodds",
    "min_visible_fraction", "door_leaf_gap_m", "min_baseline_m", "min_bearing_deg",
)  # fmt: skip
"""The :class:`RegistrarConfig` fields ``--sweep-policy FIELD=...`` (no class) may change."""


def _changed(cfg: RegistrarConfig, class_name: str, name: str, value: float) -> RegistrarConfig:
    if not class_name:
        return replace(cfg, **{name: value})  # type: ignore[arg-type]
    if class_name == "all":
        return cfg.with_all_policies(**{name: value})
    return cfg.with_policy(class_name, **{name: value})


def parse_policy_change(text: str) -> list[tuple[str, str, float]]:
    """``"rubbish_bin.max_length_m=0.6,0.9"`` -> one (class, field, value) per value (class ``all``: every class, each
    mapped on its own, so one sweep tunes all); InputError for an unknown class or field, a value that is no number,
    or one the policy refuses (e.g. a gate of 0)."""
    head, sep, values = text.partition("=")
    class_name, dot, name = head.strip().rpartition(".")
    if not sep or not name:
        raise InputError(f"expected [CLASS.]FIELD=V1,V2,... such as rubbish_bin.max_length_m=0.6,0.9, got {text!r}")
    if not dot:
        if name not in REGISTRAR_FIELDS:
            raise InputError(f"unknown registrar field {name!r} in {text!r}; one of {', '.join(REGISTRAR_FIELDS)} "
                             f"(or CLASS.FIELD with a field of {', '.join(POLICY_FIELDS)})")  # fmt: skip
    elif class_name not in (*CLASSES, "all"):
        raise InputError(f"unknown class {class_name!r} in {text!r}; known classes: {', '.join(CLASSES)} (or all)")
    elif name not in POLICY_FIELDS:
        raise InputError(f"unknown policy field {name!r} in {text!r}; one of {', '.join(POLICY_FIELDS)}")
    out = []
    for v in values.split(","):
        try:
            value: float = int(v) if name == "confirm_total" else float(v)
        except ValueError:
            kind = "a whole number" if name == "confirm_total" else "a number"
            raise InputError(f"{v.strip()!r} in {text!r} is not {kind}") from None
        _changed(RegistrarConfig(), class_name, name, value)  # InputError for a value the policy refuses
        out.append((class_name, name, value))
    if not out:
        raise InputError(f"no values in {text!r}")
    return out


@dataclass(frozen=True)
class EvalConfig:
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    methods: tuple[str, ...] = ("semmap", "paper", "naive", "distance")
    noise: str = "default"
    detector: str = "oracle"
    width: int = 320
    height: int = 240
    max_frames: int | None = None
    min_gt_frames: int = 3
    workers: int = 2
    conf: float | None = None
    """Detector confidence threshold for every method (None: the model's own, see OnnxDetector; the oracle's
    detections are all kept)."""
    confirm: tuple[int, int] | None = None
    """semmap's (N, M) confirmation rule for every class (None: the model's tuned ``semmap_confirm`` rules,
    else the per-class defaults)."""
    variants: tuple[Variant, ...] = ()
    """Extra semmap runs on the same frames and detections, scored like methods (a parameter sweep)."""
    errors: bool = False
    """Also list semmap's wrong landmarks and missed objects with their likeliest causes (``--errors``)."""
    doorways: bool = True
    """semmap places door landmarks at the doorways of the building's occupancy map (the world's exact grid,
    as a prior SLAM map would give it); False: where their points are."""
    weak_conf: float | None = WEAK_CONF
    """semmap is also given each frame's detections from this score up to their class's threshold, as weak
    evidence: a confirmed landmark of its class within the class's gate of one is not counted as missed (None or 1:
    none; the oracle gets none, as the service gets none with a robot's own detections)."""
    cache: str | None = None
    """Directory for rendered frames and the model's detections (``engine.eval.cache``): written by the first
    run of a building, read back by later ones, which then only map and score (None: render and detect)."""
    exclusive_masks: bool = True
    """The model's masks of one class (of its ``EXCLUSIVE_CLASSES``) share no pixel (``OnnxDetector(exclusive_masks=
    ...)``); False: they overlap, as ultralytics' do (``--overlapping-masks``)."""
    slicing: Slicing | None = None
    """The model also runs on tiles of each frame (``engine.detect.slicing``, ``--slices``); None: whole frames only."""
    robots: int = 1
    """Robots mapping the building at once (``--robots``): the patrol is cut into this many stretches of equal
    length, one robot drives each, all starting together, and their frames reach one registrar interleaved by
    stamp, each robot with its own TF tree."""
    every: int = 1
    """Keep every k-th frame of the patrol (``--every``): the patrol's 10 Hz camera becomes 10/k Hz."""

    def __post_init__(self) -> None:
        if not 1 <= self.robots <= 64:
            raise InputError(f"robots must be 1 to 64, got {self.robots}")
        if not 1 <= self.every <= 100:
            raise InputError(f"every must be 1 to 100 (keep every k-th frame), got {self.every}")
        for c in [self.conf, self.weak_conf, *(x for v in self.variants for x in (v.conf, v.weak_conf))]:
            if c is not None and not 0.0 <= c <= 1.0:
                raise InputError(f"confidence thresholds must be in [0, 1], got {c}")
        uniform_config(self.confirm)  # validates N, M
        for v in self.variants:
            v.registrar_config()  # validates its rule and gate
        names = [v.name for v in self.variants]
        if len(set(names)) != len(names) or set(names) & set(self.methods):
            raise InputError(f"sweep variants repeat: {names}")
        if self.errors and "semmap" not in self.methods:
            raise InputError("listing errors needs the semmap method")
        if not self.methods and not self.variants:
            raise InputError("no methods to run; expected some of: " + ", ".join(METHODS))
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise InputError(f"unknown methods {bad}; expected some of: {', '.join(METHODS)}")
        noise_preset(self.noise)
        if self.detector != "oracle":
            resolve_model_path(self.detector)  # "model" or PATH.onnx; ModelError when it is not there
        if self.slicing is not None and self.detector == "oracle":
            raise InputError("slicing needs a model detector (--detector model or PATH.onnx), not the oracle")
        if self.cache is not None:
            ensure_cache_dir(self.cache)
        if not self.seeds or any(s < 0 for s in self.seeds):
            raise InputError(f"seeds must be non-negative integers, got {list(self.seeds)}")

    def method_names(self) -> list[str]:
        return [*self.methods, *(v.name for v in self.variants)]


def run_building(seed: int, cfg: EvalConfig) -> dict[str, Any]:
    """Map one building with every method; returns per-method landmarks' scores and timings."""
    world = generate_world(seed)
    noise = noise_preset(cfg.noise)
    robot = RobotConfig(width=cfg.width, height=cfg.height)
    run = make_run(world, robot, noise, seed)
    if cfg.cache is None:
        frames = run.frames(shade=cfg.detector != "oracle", max_frames=cfg.max_frames)  # a model needs shaded colour
        return map_and_score(world, frames, run.intrinsics, run.T_base_camera, cfg, seed)
    # Cached frames keep their colour (shading changes no depth or instance pixel), so any detector can reuse them.
    cache = FrameCache(cfg.cache, seed, cfg.noise, cfg.width, cfg.height, cfg.max_frames, _fingerprint(world, run))
    cached = cache.frames(lambda: run.frames(shade=True, max_frames=cfg.max_frames), sequence_meta(run, cfg.noise))
    return map_and_score(world, cached, run.intrinsics, run.T_base_camera, cfg, seed, cache)


def frame_cache(seed: int, cfg: EvalConfig) -> FrameCache:
    """The ``--cache`` entry ``run_building(seed, cfg)`` reads or writes (generates the world and plans the patrol,
    a second or so, to fingerprint them)."""
    if cfg.cache is None:
        raise InputError("frame_cache needs EvalConfig.cache")
    world = generate_world(seed)
    run = make_run(world, RobotConfig(width=cfg.width, height=cfg.height), noise_preset(cfg.noise), seed)
    return FrameCache(cfg.cache, seed, cfg.noise, cfg.width, cfg.height, cfg.max_frames, _fingerprint(world, run))


def _fingerprint(world: World, run: SimRun) -> str:
    """What a building's frames are rendered from: its objects, the patrol, the robot and the noise settings (a
    change to the simulator that alters any of them makes a cached building stale)."""
    h = hashlib.sha256()
    h.update(repr([o.ground_truth() for o in world.objects]).encode())
    h.update(repr((run.robot, run.noise, run.seed, run.intrinsics)).encode())
    h.update(np.ascontiguousarray(run.stamps_ns).tobytes())
    h.update(np.ascontiguousarray(run.poses).tobytes())
    h.update(np.ascontiguousarray(run.T_base_camera).tobytes())
    return h.hexdigest()[:32]


def replay_building(path: str, cfg: EvalConfig) -> dict[str, Any]:
    """Map and score a recorded sequence (``semmap sim record``) without rendering anything."""
    meta = load_meta(path)
    world = generate_world(int(meta["world_seed"]))
    K = CameraIntrinsics.from_camera_info(meta["camera_info"])
    T_base_camera = np.asarray(meta["T_base_camera"], dtype=np.float64)
    cfg = replace(cfg, noise=str(meta["noise"]), width=K.width, height=K.height)
    return map_and_score(world, replay(path), K, T_base_camera, cfg, int(meta["run_seed"]))


def map_and_score(
    world: World,
    frames: Iterable[SimFrame],
    K: CameraIntrinsics,
    T_base_camera: F64,
    cfg: EvalConfig,
    seed: int,
    cache: FrameCache | None = None,
) -> dict[str, Any]:
    """Detect, look up the pose at each image stamp, extract observations, feed every method, score.
    ``cache``: the building's frame cache, where the model's detections are read from or written to."""
    t0 = time.perf_counter()
    noise = noise_preset(cfg.noise)
    classes = {o.id: o.kind for o in world.objects if o.detectable}
    distractors = {o.id for o in world.objects if not o.detectable}
    det_rng = np.random.default_rng([seed, 2])
    # Every method sees detections at or above its own threshold; the detector runs at the lowest one.
    # The base methods keep the model's own (possibly per-class) thresholds unless --conf replaces them.
    model = None
    if cfg.detector != "oracle":
        model = load_detector(cfg.detector, threads=1, exclusive_masks=cfg.exclusive_masks, slicing=cfg.slicing)
    own = copy.copy(model) if model is not None and cfg.conf is None else None  # the model's thresholds
    base_conf = cfg.conf if cfg.conf is not None else (model.conf if model is not None else 0.0)
    confs = [base_conf] * len(cfg.methods) + [v.conf if v.conf is not None else base_conf for v in cfg.variants]
    # Weak evidence comes from a model's scores; the oracle's are a noise model's, and a robot's own (edge)
    # detections reach the service without weak ones either.
    weak_confs: list[float | None] = [None] * len(confs)
    if model is not None:
        weak_confs = [cfg.weak_conf] * len(cfg.methods) + [
            v.weak_conf if v.weak_conf is not None else cfg.weak_conf for v in cfg.variants
        ]
        model.conf = min([*confs, *model.class_conf.values(), *(w for w in weak_confs if w is not None)])
        model.class_conf = {}
    detect: Callable[[SimFrame], Detections] | None = None
    finish: Callable[[int], None] | None = None
    if model is not None and cache is not None:
        dc = DetectionCache(cache, model.info.path, model.conf, model.iou, model.max_det, model.exclusive_classes,
                            None if model.slicing is None else repr(model.slicing))
        if dc.usable():
            detect = lambda f: dc.read(f.index, f.depth_m.shape)  # noqa: E731
        else:  # detect at the cache's threshold (or lower), so later runs with other thresholds can reuse it
            model.conf = dc.conf = min(model.conf, CACHE_CONF)
            write, finish = dc.writer()

            def detect(f: SimFrame) -> Detections:
                d = model(f.color)
                write(f.index, d)
                return d

    # semmap's rule: --confirm for every class, else the one the model was tuned with (semmap_confirm), if any.
    own_confirm = model.class_confirm if model is not None and cfg.confirm is None else {}
    base_registrar = uniform_config(cfg.confirm) if cfg.confirm else per_class_confirm(own_confirm)
    # The building's doorways, for semmap's door placement (built once, only if a run uses them).
    wants = [cfg.doorways if v.doorways is None else v.doorways for v in cfg.variants]
    doorways = Doorways(world.occupancy()) if cfg.doorways or any(wants) else None
    base_doors = doorways if cfg.doorways else None
    methods: list[Method] = [
        SemmapMethod(base_registrar, base_doors) if m == "semmap" else make_method(m) for m in cfg.methods
    ] + [
        SemmapMethod(v.registrar_config(base_registrar), doorways if want else None)
        for v, want in zip(cfg.variants, wants, strict=True)
    ]
    names = cfg.method_names()
    buffers: dict[str, TransformBuffer] = {}
    seen_frames: dict[int, int] = {}
    min_px = max(int(noise.detector.min_pixels * (K.width * K.height) / (640 * 480)), 20)
    # What each method is fed: "own" = the model's thresholds, a number = every class at that score.
    base_key: Any = "own" if own is not None else base_conf
    keys: list[Any] = [base_key] * len(cfg.methods) + [v.conf if v.conf is not None else base_key for v in cfg.variants]
    raw_by_class: dict[Any, dict[str, int]] = {k: {} for k in keys}  # detections kept, per threshold
    detected: dict[int, int] = {}  # --errors: frames with a detection of an object's class mostly on it (semmap's)
    render_s = map_s = 0.0
    n_frames = 0
    t_render = time.perf_counter()  # time spent inside the frame source (rendering, or reading)
    for source, frame in fleet(thin(frames, cfg.every), cfg.robots):
        buf = buffers.get(source)
        if buf is None:  # each robot has its own TF tree
            buf = buffers[source] = TransformBuffer(cache_ns=30_000_000_000)
            buf.add("base_link", "camera_optical", 0, T_base_camera, static=True)
        for e in frame.tf:
            buf.add(e.parent, e.child, e.stamp_ns, e.T)
        ids, counts = np.unique(frame.instance_ids, return_counts=True)
        for i, n in zip(ids.tolist(), counts.tolist(), strict=True):
            if i in classes and n >= min_px:
                seen_frames[i] = seen_frames.get(i, 0) + 1
        if model is None:
            det = oracle_detect(frame.instance_ids, classes, noise.detector, det_rng, distractors)
        else:
            det = detect(frame) if detect is not None else model(frame.color)
        t_map = time.perf_counter()
        T = buf.lookup("map", "camera_optical", frame.stamp_ns)
        by_key: dict[Any, list[Observation]] = {}
        weak_by: dict[tuple[Any, float], list[WeakDetection]] = {}
        for key in dict.fromkeys(keys):
            if key == "own" and own is not None:
                strong = own.passes(det)  # the model's per-class thresholds, as the service applies them
            else:
                strong = det.scores >= np.float32(0.0 if key == "own" else key)
            kept = det if strong.all() else det[np.flatnonzero(strong)]
            by_key[key], _rej = extract_observations(kept, frame.depth_m, K, T, frame.stamp_ns)
            for wc in {w for k, w in zip(keys, weak_confs, strict=True) if k == key and w is not None}:
                faint = np.flatnonzero(~strong & (det.scores >= wc))
                weak_by[key, wc] = (
                    weak_detections(det[faint], frame.depth_m, K, T, frame.stamp_ns) if len(faint) else []
                )
            tally = raw_by_class[key]
            for name in kept.class_names:
                tally[name] = tally.get(name, 0) + 1
            if cfg.errors and key == base_key:
                for i in _detected_objects(kept, frame.instance_ids, classes):
                    detected[i] = detected.get(i, 0) + 1
        view = View(K, T, frame.depth_m)
        for m, key, floor in zip(methods, keys, weak_confs, strict=True):
            if isinstance(m, SemmapMethod):
                m.step(frame.stamp_ns, by_key[key], view, weak_by[key, floor] if floor is not None else (), source)
            else:
                m.step(frame.stamp_ns, by_key[key], view)
        t_end = time.perf_counter()
        render_s += t_map - t_render
        map_s += t_end - t_map
        n_frames += 1
        t_render = time.perf_counter()
    if finish is not None:
        finish(n_frames)
    gt = [g for g in world.ground_truth() if seen_frames.get(g.id, 0) >= cfg.min_gt_frames]
    out: dict[str, Any] = {
        "seed": seed,
        "robots": cfg.robots,
        "every": cfg.every,
        "conf": base_conf,
        "class_conf": dict(own.class_conf) if own is not None else {},
        "class_confirm": {c: f"{n}/{m}" for c, (n, m) in own_confirm.items()},
        "doorways": cfg.doorways,
        "frames": n_frames,
        "gt_total": len(world.ground_truth()),
        "gt_observable": len(gt),
        "seconds": time.perf_counter() - t0,
        "render_and_detect_s": render_s,
        "map_s": map_s,
        "methods": {},
    }
    for name, m, key in zip(names, methods, keys, strict=True):
        lms = m.landmarks()
        out["methods"][name] = {
            "overall": score(lms, gt, sum(raw_by_class[key].values())),
            "per_class": score_by_class(lms, gt, raw_by_class[key]),
        }
        if cfg.errors and name == "semmap":
            others = [o.ground_truth() for o in world.objects if not o.detectable]
            retired = m.retired() if isinstance(m, SemmapMethod) else []
            found = explain_errors(lms, gt, others, seen=seen_frames, detected=detected, retired=retired)
            out["errors"] = {"seed": seed, **found}
    return out


def thin(frames: Iterable[SimFrame], every: int) -> Iterator[SimFrame]:
    """Every ``every``-th frame (the first one first); the TF edges of the frames left out travel with the next
    frame kept, so the TF tree stays complete."""
    if every == 1:
        yield from frames
        return
    pending: list[TFEdge] = []
    for k, frame in enumerate(frames):
        pending += frame.tf
        if k % every == 0:
            yield replace(frame, tf=pending)
            pending = []


def fleet(frames: Iterable[SimFrame], robots: int) -> Iterator[tuple[str, SimFrame]]:
    """(robot, frame) for ``robots`` robots driving one patrol together: the patrol is cut into that many stretches
    of (nearly) equal length, each stretch's stamps are shifted so all start at once, and the frames come in stamp
    order. One robot: the patrol as it is, from robot ``""``. More: the frames are held in memory."""
    if robots == 1:
        yield from (("", f) for f in frames)
        return
    every = list(frames)
    bounds = np.linspace(0, len(every), robots + 1).round().astype(int)
    stretches = [every[a:b] for a, b in itertools.pairwise(bounds.tolist()) if b > a]
    if not stretches:
        return

    # A stretch's first frame also carries the edges the frame before it brought, so its pose can be
    # interpolated from the start.
    firsts = [[*(stretches[r - 1][-1].tf if r else []), *s[0].tf] for r, s in enumerate(stretches)]
    starts = [min([s[0].stamp_ns, *(e.stamp_ns for e in tf)]) for s, tf in zip(stretches, firsts, strict=True)]
    timed: list[list[tuple[int, int, str, SimFrame]]] = []
    for r, stretch in enumerate(stretches):
        shift = starts[r] - starts[0]
        out = []
        for k, f in enumerate(stretch):
            tf = firsts[r] if k == 0 else f.tf
            moved = [replace(e, stamp_ns=e.stamp_ns - shift) for e in tf]
            g = replace(f, stamp_ns=f.stamp_ns - shift, true_stamp_ns=f.true_stamp_ns - shift, tf=moved)
            out.append((g.stamp_ns, r, f"robot{r + 1}", g))
        timed.append(out)
    for _stamp, _r, name, frame in heapq.merge(*timed, key=lambda t: (t[0], t[1])):
        yield name, frame


def _detected_objects(det: Detections, instance_ids: NDArray[np.int32], classes: dict[int, str]) -> set[int]:
    """Objects that a detection of their own class lies on: the object with the most pixels under its mask,
    if they are at least a quarter of the mask (a mask that bleeds past a thin object still counts)."""
    hit: set[int] = set()
    for name, mask in zip(det.class_names, det.masks, strict=True):
        ids = instance_ids[mask]
        vals, counts = np.unique(ids, return_counts=True)
        objects = [(int(n), int(i)) for i, n in zip(vals, counts, strict=True) if int(i) in classes]
        if objects:
            n, i = max(objects)
            if classes[i] == name and 4 * n >= ids.size:
                hit.add(i)
    return hit


def evaluate(cfg: EvalConfig, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Every seed (in parallel processes), pooled per method and per class."""
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    workers = max(1, min(cfg.workers, len(cfg.seeds), os.cpu_count() or 1))
    if workers == 1:
        for k, seed in enumerate(cfg.seeds):
            results.append(run_building(seed, cfg))
            if progress:
                progress(k + 1, len(cfg.seeds))
    else:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            futures = [ex.submit(run_building, s, replace(cfg, workers=1)) for s in cfg.seeds]
            for k, fut in enumerate(futures):
                results.append(fut.result())
                if progress:
                    progress(k + 1, len(cfg.seeds))
    report: dict[str, Any] = {}
    for name in cfg.method_names():
        overall = pool([r["methods"][name]["overall"] for r in results])
        per_class = {}
        for c in CLASSES:
            parts = [r["methods"][name]["per_class"][c] for r in results if c in r["methods"][name]["per_class"]]
            if parts:
                per_class[c] = public(pool(parts))
        overall = public(overall)
        overall["frames"] = sum(r["frames"] for r in results)
        overall["seconds"] = sum(r["seconds"] for r in results)
        report[name] = {"overall": overall, "per_class": per_class}
    peak_kb = max(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    )
    report["_run"] = {
        "seeds": list(cfg.seeds),
        "noise": cfg.noise,
        "detector": cfg.detector,
        "conf": results[0]["conf"],
        "class_conf": results[0]["class_conf"],
        "confirm": list(cfg.confirm) if cfg.confirm else None,
        "class_confirm": results[0]["class_confirm"],
        "doorways": cfg.doorways,
        "weak_conf": cfg.weak_conf,
        "resolution": [cfg.width, cfg.height],
        "slicing": None if cfg.slicing is None else cfg.slicing.spec,
        "frames": sum(r["frames"] for r in results),
        "wall_s": time.perf_counter() - t0,
        "render_and_detect_s": sum(r["render_and_detect_s"] for r in results),
        "map_s": sum(r["map_s"] for r in results),
        "peak_rss_mb": peak_kb / 1024,
        "buildings": [{k: r[k] for k in ("seed", "frames", "gt_total", "gt_observable", "seconds")} for r in results],
    }
    if cfg.errors:
        listed = [r["errors"] for r in results]
        report["_errors"] = {"causes": error_causes(listed), "buildings": listed}
    return report


def format_table(report: dict[str, Any], methods: Sequence[str]) -> str:
    w = max(9, *(len(m) for m in methods))
    head = (
        f"{'method':<{w}} {'class':<18} {'raw':>6} {'lm':>4} {'gt':>4} {'RER':>6} {'P':>6} {'R':>6} {'F1':>6} "
        f"{'over':>4} {'err50':>6} {'err95':>6} {'IoU50':>6}"
    )
    lines = [head, "-" * len(head)]

    def fmt(v: float | None) -> str:
        return "   -  " if v is None else f"{v:6.3f}"

    for name in methods:
        rows = [("all", report[name]["overall"]), *list(report[name]["per_class"].items())]
        for cls, r in rows:
            lines.append(
                f"{name:<{w}} {cls:<18} {r['raw_detections']:>6} {r['landmarks']:>4} {r['gt_objects']:>4} "
                f"{r['rer']:6.3f} {r['precision']:6.3f} {r['recall']:6.3f} {r['f1']:6.3f} {r['oversegmented']:>4} "
                f"{fmt(r['position_error_median_m'])} {fmt(r['position_error_p95_m'])} {fmt(r['footprint_iou_median'])}"
            )
        lines.append("")
    return "\n".join(lines)
