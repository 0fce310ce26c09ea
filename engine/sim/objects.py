"""Parametric mesh families of the six classes and the distractors, in the object's own frame.

Object frame: origin on the floor below the object's footprint centre, +x along the wall it stands
against (its length), +y away from that wall (into the room or corridor), +z up. Wall-mounted
objects carry their mounting height in their vertices. Every family draws size and colour from
ranges that real objects have.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from engine.sim.mesh import Mesh, box, concat, cylinder

Rng = np.random.Generator


def jitter(rng: Rng, rgb: tuple[float, float, float], amount: float = 0.06) -> tuple[float, float, float]:
    c = np.clip(np.asarray(rgb) + rng.uniform(-amount, amount, 3), 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def pick(rng: Rng, options: list[tuple[float, float, float]]) -> tuple[float, float, float]:
    return jitter(rng, options[int(rng.integers(len(options)))])


RED = (0.78, 0.08, 0.07)
DARK = (0.08, 0.08, 0.09)
METAL = (0.62, 0.63, 0.65)


def fire_extinguisher(rng: Rng) -> Mesh:
    """Cylinder body + head + handle + hose, on a wall bracket (0.3-1.2 m) or a floor stand."""
    r = rng.uniform(0.065, 0.1)
    h = rng.uniform(0.35, 0.6)
    on_stand = rng.random() < 0.35
    z0 = rng.uniform(0.05, 0.12) if on_stand else rng.uniform(0.3, 1.2 - h * 0.5)
    y = r + 0.04
    red = jitter(rng, RED, 0.05)
    parts = [
        cylinder(r, h, (0.0, y, z0), red, 18),
        cylinder(r * 0.35, 0.07, (0.0, y, z0 + h), DARK, 10),
        box((0.12, 0.03, 0.02), (0.03, y, z0 + h + 0.08), DARK),
        box((0.02, 0.02, h * 0.8), (r + 0.01, y, z0 + h * 0.5), DARK),
    ]
    if on_stand:
        parts.append(box((2.4 * r + 0.04, 2.4 * r + 0.04, 0.03), (0.0, y, z0 - 0.015), jitter(rng, METAL)))
    else:
        parts.append(box((0.06, 0.04, 0.12), (0.0, 0.02, z0 + h * 0.6), jitter(rng, METAL)))
    return concat(parts)


def fire_hydrant(rng: Rng) -> Mesh:
    """A red hose cabinet with a glass front, wall-mounted or partly recessed."""
    w, hgt = rng.uniform(0.6, 0.85), rng.uniform(0.65, 0.9)
    depth = rng.uniform(0.06, 0.12) if rng.random() < 0.4 else rng.uniform(0.16, 0.26)  # recessed or surface
    z0 = rng.uniform(0.15, 0.7)
    red = jitter(rng, RED, 0.06)
    glass = jitter(rng, (0.7, 0.8, 0.85), 0.05)
    return concat(
        [
            box((w, depth, hgt), (0.0, depth / 2, z0 + hgt / 2), red),
            box((w * 0.8, 0.01, hgt * 0.7), (0.0, depth + 0.005, z0 + hgt * 0.55), glass),
            box((0.03, 0.02, 0.12), (w * 0.35, depth + 0.01, z0 + hgt * 0.5), DARK),
        ]
    )


def evacuation_box(rng: Rng) -> Mesh:
    """An emergency kit box on the wall with a label panel."""
    w, d, hgt = rng.uniform(0.38, 0.62), rng.uniform(0.12, 0.2), rng.uniform(0.3, 0.5)
    z0 = rng.uniform(0.9, 1.45)
    body = pick(rng, [(0.9, 0.45, 0.05), (0.1, 0.55, 0.25), (0.85, 0.15, 0.1), (0.95, 0.8, 0.1)])
    label = pick(rng, [(0.95, 0.95, 0.95), (0.1, 0.6, 0.2)])
    return concat(
        [
            box((w, d, hgt), (0.0, d / 2, z0 + hgt / 2), body),
            box((w * 0.6, 0.01, hgt * 0.35), (0.0, d + 0.005, z0 + hgt * 0.6), label),
        ]
    )


def bench(rng: Rng) -> Mesh:
    """A seat on two or four legs, with or without a back."""
    length, depth = rng.uniform(1.2, 2.0), rng.uniform(0.38, 0.5)
    seat_h, t = rng.uniform(0.4, 0.47), rng.uniform(0.035, 0.06)
    seat = pick(rng, [(0.55, 0.38, 0.22), (0.35, 0.36, 0.4), (0.2, 0.3, 0.55), (0.7, 0.7, 0.68)])
    leg = jitter(rng, METAL if rng.random() < 0.6 else DARK)
    y = depth / 2 + 0.05
    parts = [box((length, depth, t), (0.0, y, seat_h - t / 2), seat)]
    xs = [-length / 2 + 0.08, length / 2 - 0.08]
    ys = [y] if rng.random() < 0.5 else [y - depth / 2 + 0.05, y + depth / 2 - 0.05]
    for lx in xs:
        for ly in ys:
            w = depth - 0.04 if len(ys) == 1 else 0.05
            parts.append(box((0.05, w, seat_h - t), (lx, ly, (seat_h - t) / 2), leg))
    if rng.random() < 0.5:
        parts.append(box((length, 0.04, 0.4), (0.0, y - depth / 2 + 0.02, seat_h + 0.22), seat))
    return concat(parts)


def rubbish_bin(rng: Rng) -> Mesh:
    """A cylinder or box bin with a lid and a dark opening."""
    hgt = rng.uniform(0.5, 0.9)
    color = pick(rng, [(0.4, 0.42, 0.45), (0.15, 0.45, 0.2), (0.15, 0.3, 0.6), (0.1, 0.1, 0.1), (0.7, 0.7, 0.72)])
    lid = jitter(rng, (color[0] * 0.7, color[1] * 0.7, color[2] * 0.7))
    if rng.random() < 0.5:
        r = rng.uniform(0.15, 0.25)
        y = r + 0.03
        return concat(
            [
                cylinder(r, hgt, (0.0, y, 0.0), color, 18),
                cylinder(r * 1.05, 0.04, (0.0, y, hgt), lid, 18),
                box((r * 0.8, 0.01, 0.06), (0.0, y - r * 0.9, hgt - 0.08), DARK),
            ]
        )
    w, d = rng.uniform(0.3, 0.45), rng.uniform(0.3, 0.42)
    y = d / 2 + 0.03
    return concat(
        [
            box((w, d, hgt), (0.0, y, hgt / 2), color),
            box((w + 0.02, d + 0.02, 0.04), (0.0, y, hgt + 0.02), lid),
            box((w * 0.5, d * 0.4, 0.01), (0.0, y, hgt + 0.045), DARK),
        ]
    )


def door(rng: Rng, width: float, height: float, wall_t: float, open_: bool, lift: bool = False) -> tuple[Mesh, Mesh]:
    """(door, swung leaf): frame + leaf + handle in a doorway centred at x = 0 in a wall spanning
    y in [-wall_t/2, wall_t/2].

    An open door's leaf swings 90 degrees into +y (the room side), hinged at x = -width/2, and is
    returned separately: the landmark "door" is the doorway with its frame, not a panel standing
    a metre into the room. A closed door's leaf is part of the door; the second mesh is then empty.
    """
    frame = jitter(rng, METAL if lift else pick(rng, [(0.92, 0.92, 0.9), (0.45, 0.3, 0.2), (0.5, 0.5, 0.52)]))
    leaf_c = (
        jitter(rng, (0.7, 0.72, 0.75))
        if lift
        else pick(rng, [(0.62, 0.45, 0.3), (0.85, 0.85, 0.82), (0.35, 0.45, 0.6), (0.55, 0.2, 0.15)])
    )
    ft = 0.06
    parts = [
        box((ft, wall_t + 0.04, height), (-width / 2 - ft / 2, 0.0, height / 2), frame),
        box((ft, wall_t + 0.04, height), (width / 2 + ft / 2, 0.0, height / 2), frame),
        box((width + 2 * ft, wall_t + 0.04, ft), (0.0, 0.0, height + ft / 2), frame),
    ]
    leaf_t = 0.045
    if lift:
        half = width / 2
        parts += [
            box((half - 0.01, leaf_t, height), (-half / 2, 0.0, height / 2), leaf_c),
            box((half - 0.01, leaf_t, height), (half / 2, 0.0, height / 2), leaf_c),
        ]
    elif open_:
        leaf = concat(
            [
                box(
                    (leaf_t, width, height - 0.01),
                    (-width / 2 + leaf_t / 2, wall_t / 2 + width / 2, height / 2),
                    leaf_c,
                ),
                box((0.02, 0.12, 0.03), (-width / 2 + leaf_t + 0.03, wall_t / 2 + width - 0.1, 1.0), METAL),
            ]
        )
        return concat(parts), leaf
    else:
        parts.append(box((width, leaf_t, height - 0.01), (0.0, 0.0, height / 2), leaf_c))
        for side in (-1, 1):
            parts.append(box((0.12, 0.03, 0.03), (width / 2 - 0.12, side * (leaf_t / 2 + 0.03), 1.0), METAL))
    return concat(parts), Mesh.empty()


# ---------------------------------------------------------------------------- distractors
def plant_pot(rng: Rng) -> Mesh:
    r, h = rng.uniform(0.15, 0.3), rng.uniform(0.3, 0.55)
    pot = pick(rng, [(0.6, 0.3, 0.15), (0.85, 0.85, 0.8), (0.2, 0.2, 0.22)])
    green = jitter(rng, (0.15, 0.45, 0.15), 0.1)
    y = r + 0.05
    return concat(
        [cylinder(r, h, (0.0, y, 0.0), pot, 14), cylinder(r * 1.4, rng.uniform(0.4, 0.9), (0.0, y, h), green, 8)]
    )


def chair(rng: Rng) -> Mesh:
    s = rng.uniform(0.4, 0.5)
    c = pick(rng, [(0.2, 0.2, 0.25), (0.6, 0.15, 0.1), (0.3, 0.4, 0.6), (0.8, 0.8, 0.78)])
    y = s / 2 + 0.05
    parts = [box((s, s, 0.05), (0.0, y, 0.45), c), box((s, 0.04, 0.42), (0.0, y - s / 2 + 0.02, 0.68), c)]
    for dx in (-1, 1):
        for dy in (-1, 1):
            parts.append(box((0.03, 0.03, 0.43), (dx * (s / 2 - 0.03), y + dy * (s / 2 - 0.03), 0.215), METAL))
    return concat(parts)


def sign(rng: Rng) -> Mesh:
    w, h = rng.uniform(0.3, 0.8), rng.uniform(0.15, 0.4)
    c = pick(rng, [(0.1, 0.5, 0.2), (0.95, 0.95, 0.95), (0.15, 0.25, 0.6), (0.9, 0.75, 0.1)])
    return box((w, 0.02, h), (0.0, 0.01, rng.uniform(1.6, 2.2)), c)


def radiator(rng: Rng) -> Mesh:
    w, h = rng.uniform(0.6, 1.4), rng.uniform(0.4, 0.6)
    c = jitter(rng, (0.93, 0.93, 0.9), 0.03)
    z0 = rng.uniform(0.1, 0.2)
    fins = [box((0.03, 0.08, h), (x, 0.06, z0 + h / 2), c) for x in np.arange(-w / 2, w / 2, 0.08)]
    return concat([box((w, 0.02, h), (0.0, 0.02, z0 + h / 2), c), *fins])


FAMILIES: dict[str, Callable[[Rng], Mesh]] = {
    "fire_extinguisher": fire_extinguisher,
    "fire_hydrant": fire_hydrant,
    "evacuation_box": evacuation_box,
    "bench": bench,
    "rubbish_bin": rubbish_bin,
}
DISTRACTORS: dict[str, Callable[[Rng], Mesh]] = {
    "plant_pot": plant_pot,
    "chair": chair,
    "sign": sign,
    "radiator": radiator,
}
