"""Registration settings: the continuous-frame constraint, association gates, evidence weights."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

from engine.classes import CLASSES
from engine.errors import InputError


@dataclass(frozen=True)
class ClassPolicy:
    """Per-class rules of the continuous-frame dynamic constraint and association."""

    confirm_hits: int = 3
    """N: a track becomes a landmark once matched in at least N ..."""
    confirm_window: int = 5
    """... of the last M frames (M). A tentative track unmatched for M frames expires."""
    gate_m: float = 0.30
    """An observation may match a track when its centroid lies within this distance of the track's
    footprint (or the track's centroid within this distance of the observation's footprint)."""
    max_length_m: float = 3.0
    """A match must not stretch the fused footprint's long side beyond this (keeps neighbours apart)."""
    depth_prior_m: float = 0.0
    """Amodal completion: a camera sees an object's front, not its back. A footprint thinner than
    this typical depth is widened to it, away from where the object was seen from."""
    min_length_m: float = 0.0
    """A tentative track is confirmed only once the full extent of its points is at least this long
    (0: no condition). A door seen only as one jamb lies half a doorway from the door's centre; with
    this it waits, still tentative, for the rest of the doorway instead of becoming a misplaced landmark."""
    confirm_total: int = 0
    """Sparse confirmation (0: off): a tentative track is also confirmed once matched in this many frames in all,
    and a weak detection (``Registrar.step(weak=...)``) lying on it keeps it from expiring (its M frames count from
    the last strong or weak sighting). An object a detector scores near its class's threshold is detected in
    scattered frames, rarely N of M in a row, while weak detections show it is still there."""
    apart_m: float = 0.0
    """Two objects side by side (0: off): two tracks matched in the same frame to observations whose centroids lie
    at least this far apart, in ``APART_FRAMES`` frames or more, are two objects, and a track confirmed later is not
    merged into the other as its duplicate. A detector's early masks of two bins side by side span both, so the
    first landmark's footprint covers both, and every track of the second bin would otherwise join it. Shorter than
    the class's objects: one object detected twice in a frame gives two observations closer than that."""

    max_bottom_m: float = 0.0
    """Stands on the floor (0: no condition): a tentative track is confirmed only once its points reach down to
    within this height of the floor (map z = 0). A bench or a bin stands on the floor; a magazine rack on a worktop,
    a table top or a cabinet front above a counter, each of them something a detector has taken for a bench, does
    not (``MOUNTING``)."""
    min_top_m: float = 0.0
    """Is tall (0: no condition): a tentative track is confirmed only once its points reach up to this height. A door
    spans from the floor to above a person's head; a fridge front, a panel or a cupboard door below a worktop is no
    doorway (``MOUNTING``)."""

    max_wall_m: float = 0.0
    """Hangs on a wall (0: no condition): where the registrar knows the building's occupancy map, a tentative track
    is confirmed only once its footprint comes within this distance of an occupied cell. A hydrant cabinet or an
    evacuation box hangs on a wall; a cabinet front in the middle of a room, a poster on a free-standing display
    does not (``MOUNTING``)."""

    def __post_init__(self) -> None:
        if not 0 <= self.max_wall_m <= 3:
            raise InputError(f"need max_wall_m in [0, 3] m, got {self.max_wall_m}")
        if not 0 <= self.max_bottom_m <= 3 or not 0 <= self.min_top_m <= 3:
            raise InputError(f"need max_bottom_m and min_top_m in [0, 3] m, got {self.max_bottom_m}, {self.min_top_m}")
        if not (1 <= self.confirm_hits <= self.confirm_window):
            raise InputError(f"need 1 <= confirm_hits <= confirm_window, got {self.confirm_hits}/{self.confirm_window}")
        if not 0 <= self.confirm_total <= 64:
            raise InputError(f"confirm_total must be 0 (off) to 64, got {self.confirm_total}")
        if self.gate_m <= 0 or self.max_length_m <= 0:
            raise InputError(f"gate_m and max_length_m must be positive, got {self.gate_m}, {self.max_length_m}")
        if not 0 <= self.apart_m < self.max_length_m:
            raise InputError(f"need 0 <= apart_m < max_length_m, got {self.apart_m}, {self.max_length_m}")
        if not 0 <= self.min_length_m < self.max_length_m:
            raise InputError(f"need 0 <= min_length_m < max_length_m, got {self.min_length_m}, {self.max_length_m}")


# Longest plausible footprint per class (real objects, with margin for depth noise).
_MAX_LENGTH = {
    "door": 2.6,
    "rubbish_bin": 0.9,
    "bench": 3.2,
    "fire_extinguisher": 0.9,
    "fire_hydrant": 1.6,
    "evacuation_box": 1.2,
}

# Typical footprint depth per class (real objects): a door frame through a wall, a bin, a bench
# seat, an extinguisher with its bracket, hose cabinets and kit boxes on walls. Chosen on simulated
# buildings 6 and 7 (typical rather than minimum depths: median IoU 0.57/0.58 -> 0.62/0.69), never
# on the reported buildings 1-5.
_DEPTH_PRIOR = {
    "door": 0.18,
    "rubbish_bin": 0.36,
    "bench": 0.42,
    "fire_extinguisher": 0.17,
    "fire_hydrant": 0.14,
    "evacuation_box": 0.16,
}

# Association gate per class (default 0.30 m). A door is a doorway: a detector sees an open door as its
# parts (two jambs a door's width apart, the leaf at the hinge), each one a "door" whose points lie up to a
# door's width from the rest; a door-wide gate lets them join one track while max_length_m keeps two doors
# apart. Chosen on simulated buildings 6-10 (MS-YOLO, 37 epochs: door F1 0.63 -> 0.68 at the same
# thresholds; the oracle's F1 0.990 at both gates), never on the reported buildings 1-5.
_GATE = {"door": 1.2}

# Shortest plausible footprint per class before a track is confirmed (default 0: none). A bench seats two or more
# (the simulator's are 1.2-2.0 m long); a chair taken for a bench is 0.4-0.6 m. Chosen on simulated buildings
# 6-10 (7-bit INT8 MS-YOLO: F1 0.952 -> 0.956 at 0.8 and 1.0 m, one chair fewer, no bench lost; 0.6 m changed
# nothing), never on the reported buildings 1-5, whose error listing (chairs taken for benches) prompted it.
# A door is a doorway's width: a door track whose points span less than 0.7 m waits for the rest of it, unless the
# occupancy map shows a doorway at least that wide where it lies (a door seen as one jamb is as wide as its doorway;
# a bin taken for a door is not). Chosen on buildings 6-15 (7-bit INT8 MS-YOLO with weak evidence and thresholds
# tuned with it: door F1 0.966 -> 0.974 at 0.65-0.8 m, the two door landmarks on bins gone, no true door lost; 0.5 m
# changed nothing, 1.0 m lost a true door), never on 1-5. Without doorway placement 0.4-0.8 m gave no gain.
_MIN_LENGTH = {"bench": 0.8, "door": 0.7}

# Two objects side by side (``ClassPolicy.apart_m``, default 0: off). Bins stand in pairs; the detector's early masks
# of a pair span both (tracing building 6: every mask held a fifth to a half of the neighbour), the first landmark
# covers both, and the second bin's tracks joined it as duplicates. Chosen on simulated buildings 6-15 with the
# detector's exclusive masks (bin F1 0.903 -> 0.921 at 0.2-0.35 m, nothing else changed; 6-19: 0.886 ->
# 0.899 at 0.25-0.3 m), never on 1-5. Extinguishers stand in pairs too, but 0.2-0.25 m changed nothing on 6-19.
_APART = {"rubbish_bin": 0.3}

APART_FRAMES = 2
"""Frames in which two tracks must be seen apart (``ClassPolicy.apart_m``) before they are two objects."""

WEAK_CONF = 0.2
"""Detections from this score up to their class's threshold are the registrar's weak evidence: a confirmed
landmark of its class within the class's gate of one is not counted as missed (``Registrar.step(weak=...)``).
A detector's score for an object falls as the robot comes close or sees it at an angle; below the class's
threshold (chosen for new landmarks' precision) it is still no sign that the object is gone. Chosen on simulated
buildings 6-15 with the 7-bit INT8 MS-YOLO (F1 0.946 -> 0.956 on 6-10 and 0.947 -> 0.970 on 11-15; 0.1 and
0.25-0.4 as good or up to 0.004 worse, 0.5 worse), never on the reported buildings 1-5 (whose error listing,
objects "mapped, then retired", prompted it)."""

MOUNTING: Mapping[str, tuple[float, float, float]] = MappingProxyType(
    {
        "bench": (0.30, 0.0, 0.0),
        "rubbish_bin": (0.30, 0.0, 0.0),
        "door": (0.30, 1.50, 0.0),
        "fire_hydrant": (0.0, 0.0, 0.30),
        "evacuation_box": (0.0, 0.0, 0.30),
    }
)
"""(``max_bottom_m``, ``min_top_m``, ``max_wall_m``) per class: where an object of the class stands. Benches and
bins stand on the floor; a door reaches from the floor to above 1.5 m. Hydrant cabinets and evacuation boxes hang
on a wall, at any height: their footprint comes within 0.3 m of an occupied cell of the occupancy map (a cabinet's
back is on the wall; the margin covers a map's wall thickness and registration error). Extinguishers stand on the
floor or hang on a wall, in a room or a corridor: no rule. Margins: on simulated building 1 the
fused points of the true benches, bins and doors reach down to 0.03-0.22 m (mask erosion keeps the lowest
centimetres of thin legs out), the doors up to 1.93-2.10 m; the false benches of a real kitchen (stands and racks on
a worktop, a magazine on a table, the table top) lie at 0.72 m and above."""

DEFAULT_POLICIES: Mapping[str, ClassPolicy] = MappingProxyType(
    {
        name: ClassPolicy(
            max_length_m=_MAX_LENGTH[name],
            depth_prior_m=_DEPTH_PRIOR[name],
            gate_m=_GATE.get(name, 0.30),
            min_length_m=_MIN_LENGTH.get(name, 0.0),
            apart_m=_APART.get(name, 0.0),
            max_bottom_m=MOUNTING.get(name, (0.0, 0.0, 0.0))[0],
            min_top_m=MOUNTING.get(name, (0.0, 0.0, 0.0))[1],
            max_wall_m=MOUNTING.get(name, (0.0, 0.0, 0.0))[2],
        )
        for name in CLASSES
    }
)


@dataclass(frozen=True)
class RegistrarConfig:
    """Everything the :class:`~engine.registration.Registrar` can be tuned with.

    Confidence is kept in log-odds: each match adds ``hit_logodds * weight``, each frame in which a
    confirmed landmark should have been seen but was not subtracts ``miss_logodds``; below
    ``retire_logodds`` it is retired. With the defaults a landmark at full confidence is retired
    after about 12 frames of clear view without a detection.
    """

    policies: Mapping[str, ClassPolicy] = field(default_factory=lambda: DEFAULT_POLICIES)
    voxel_m: float = 0.04
    """Voxel edge of each landmark's accumulated points."""
    max_points: int = 1500
    """Voxels kept per landmark (least-seen dropped first)."""
    hit_logodds: float = 0.85
    miss_logodds: float = 0.4
    max_logodds: float = 3.5
    retire_logodds: float = -1.0
    miss_view_cos: float = 0.7
    """A miss counts only when the camera looks at the landmark from within this cosine (0.7: 45 degrees) of
    the mean direction it was detected from (-1: from anywhere; a landmark with no detection direction, e.g.
    imported, counts misses from anywhere). A detector that misses an object seen from a side it was seldom
    detected from says little about whether the object is still there. Chosen on simulated buildings 6-10
    (an 84-epoch MS-YOLO: F1 0.942 -> 0.950 at 0.7 and 0.87, 0.943 at 0.5; 3 doors fewer retired), never on the
    reported buildings 1-5. Limits: the mean of widely spread directions is a poor summary (an object passed
    along a corridor is seen from both ends), a histogram of bearings would be better; and the simulated
    buildings have no removed objects, so what this costs in retiring objects that are really gone was not
    measured."""
    min_visible_fraction: float = 0.6
    """A miss counts only when this fraction of the landmark's sample points is in view and unoccluded."""
    visible_min_range_m: float = 0.4
    visible_max_range_m: float = 4.0
    occlusion_tol_m: float = 0.20
    merge_overlap: float = 0.5
    """A track about to be confirmed whose footprint lies this much (intersection over the smaller)
    inside a landmark of its class joins that landmark instead of becoming a duplicate."""
    class_conflict_overlap: float = 0.0
    """One object, two classes (0: off, the default): a detector that calls one object by two names now and then
    makes two landmarks in one place. When a landmark is seen, a landmark of another class whose footprint lies at
    least this much (intersection over the smaller) inside its own, whose height range overlaps its own by at least
    half the shorter one's, and which has at most 1/``class_conflict_ratio`` of its observations is retired.
    Measured on simulated buildings 6-15 (7-bit INT8 MS-YOLO): F1 0.972 -> 0.973 (one false bin fewer)
    at overlap 0.7-0.9 with ratio 3; ratios 1-2 also retired true objects (0.968-0.971), 4-6 changed nothing; on 1-5
    0.8 / 3 changed nothing. Off by default: one object is thin evidence, and real buildings put different objects
    in one place (an extinguisher inside a hose cabinet), which the simulator does not."""
    door_leaf_gap_m: float = 0.3
    """An open door's leaf (0: off): a door track at no doorway of the map, within this distance of a door landmark
    placed at a doorway, is that door's leaf swung open beside it (a panel a detector calls a door). It is never
    confirmed, and a door landmark that turns out to be one (mapped before its door) is retired. Needs the map's
    doorways (``Registrar(doorways=...)``). Where it came from: door landmarks 0.9 m long, their centres 0.93-0.95 m
    from a true door's, just beyond a doorway's reach (buildings 12 and 1). Chosen on simulated buildings 6-19:
    F1 0.963 -> 0.967 at 0.15-0.5 m (4 false doors fewer, no true door lost; 0.05: 0.966), never on
    1-5. Limit: a real door at no doorway of the map (closed while it was mapped) within this of an open one is
    taken for its leaf."""
    class_conflict_ratio: float = 3.0
    """How many times the other class's observations the stronger landmark needs (``class_conflict_overlap``)."""
    min_baseline_m: float = 0.3
    """More than one standpoint (0: off): a tentative track is confirmed only once it was seen from camera positions
    at least this far apart, or from directions at least ``min_bearing_deg`` apart. A false detection that persists
    while the robot stands still (a poster, a reflection) is seen from one place only; a real object the robot
    passes or turns around is seen from several. Weak sightings (``Registrar.step(weak=...)``) count as standpoints;
    observations without a camera (imported points) pass. Measured with the shipped INT8 MS-YOLO on simulated
    buildings 1-5 (F1): off 0.979, 0.3 m 0.957, 0.5 m 0.942 (objects the detector scores above threshold only over a
    short stretch of the patrol); the five real Redwood frames replayed six times, every detection from score 0.3:
    3 false landmarks with the height rules alone, none at 0.3 m. 0.3 m was chosen between those two values on
    buildings 1-5 themselves, not on buildings kept apart for tuning."""
    merge_confirmed: bool = True
    """Two confirmed landmarks of one class that come to overlap (``merge_overlap``) when one is seen are one object:
    the younger is fused into the older. Two robots seeing one hydrant cabinet from its two sides at once confirmed
    two partial footprints 0.15 m apart (simulated building 5, two robots)."""
    min_bearing_deg: float = 15.0
    """See ``min_baseline_m``."""

    def __post_init__(self) -> None:
        missing = [c for c in CLASSES if c not in self.policies]
        if missing:
            raise InputError(f"RegistrarConfig.policies lacks classes {missing}")
        if self.voxel_m <= 0 or self.max_points < 8 or self.miss_logodds <= 0 or self.hit_logodds <= 0:
            raise InputError(f"invalid RegistrarConfig: {self}")
        if not (self.retire_logodds < 0 < self.max_logodds):
            raise InputError("need retire_logodds < 0 < max_logodds")
        if not -1 <= self.miss_view_cos < 1:
            raise InputError(f"miss_view_cos must be in [-1, 1), got {self.miss_view_cos}")
        if not 0 <= self.min_baseline_m <= 10 or not 0 <= self.min_bearing_deg <= 180:
            raise InputError(
                f"need min_baseline_m in [0, 10] m and min_bearing_deg in [0, 180], got {self.min_baseline_m}, "
                f"{self.min_bearing_deg}"
            )
        if not 0 <= self.door_leaf_gap_m <= 2:
            raise InputError(f"door_leaf_gap_m must be in [0, 2] m, got {self.door_leaf_gap_m}")
        if not 0 <= self.class_conflict_overlap <= 1 or self.class_conflict_ratio < 1:
            raise InputError(f"need 0 <= class_conflict_overlap <= 1 and class_conflict_ratio >= 1, got "
                             f"{self.class_conflict_overlap}, {self.class_conflict_ratio}")  # fmt: skip

    def policy(self, class_name: str) -> ClassPolicy:
        return self.policies[class_name]

    def with_policy(self, class_name: str, **changes: float | int) -> RegistrarConfig:
        """A copy with one class's policy changed, e.g. ``cfg.with_policy("door", confirm_hits=5)``."""
        if class_name not in CLASSES:
            raise InputError(f"unknown class {class_name!r}; known classes: {', '.join(CLASSES)}")
        policies = dict(self.policies)
        policies[class_name] = replace(policies[class_name], **changes)  # type: ignore[arg-type]
        return replace(self, policies=MappingProxyType(policies))

    def with_all_policies(self, **changes: float | int) -> RegistrarConfig:
        """A copy with the same change applied to every class's policy."""
        policies = {name: replace(p, **changes) for name, p in self.policies.items()}  # type: ignore[arg-type]
        return replace(self, policies=MappingProxyType(policies))


def parse_confirm_rule(text: str) -> tuple[int, int]:
    """``"N/M"`` -> (N, M) with 1 <= N <= M; ValueError otherwise."""
    n_text, sep, m_text = text.partition("/")
    if not sep or not n_text.strip().isdigit() or not m_text.strip().isdigit():
        raise ValueError(f"expected a rule N/M such as 5/8, got {text!r}")
    n, m = int(n_text), int(m_text)
    if not 1 <= n <= m:
        raise ValueError(f"a rule N/M needs 1 <= N <= M, got {text!r}")
    return n, m


def uniform_config(
    confirm: tuple[int, int] | None = None, gate_m: float | None = None, base: RegistrarConfig | None = None
) -> RegistrarConfig | None:
    """``base`` (or the defaults) with an (N, M) confirmation rule and/or a gate applied to every class;
    ``base`` itself when neither is given. InputError for an invalid rule or gate."""
    changes: dict[str, float | int] = {}
    if confirm is not None:
        changes.update(confirm_hits=confirm[0], confirm_window=confirm[1])
    if gate_m is not None:
        changes["gate_m"] = gate_m
    if not changes:
        return base
    return (base or RegistrarConfig()).with_all_policies(**changes)


def per_class_confirm(
    rules: Mapping[str, tuple[int, int]], base: RegistrarConfig | None = None
) -> RegistrarConfig | None:
    """``base`` (or the defaults) with an (N, M) confirmation rule for each class ``rules`` names, e.g. a
    detector's tuned ``{"door": (5, 8)}``; ``base`` itself when ``rules`` is empty."""
    if not rules:
        return base
    cfg = base or RegistrarConfig()
    for name, (n, m) in rules.items():
        cfg = cfg.with_policy(name, confirm_hits=n, confirm_window=m)
    return cfg
