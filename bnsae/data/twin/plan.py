"""Which object, background, point cloud and quirks each image gets, and Cornell's id scheme.

Each object (an object id with fixed size and colours) appears in consecutive images with a new pose
each, as many as Cornell's objects do (``ShapeConfig.images_per_object``; object-wise folds need
that); the families take turns in a shuffled rotation, thinned by ``ShapeConfig.family_weights``.
Backgrounds are sessions: contiguous blocks of images.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .config import QuirkConfig, ShapeConfig


def image_ids(n: int) -> list[int]:
    """Cornell's id scheme: 0100-0949 first (850 ids), then 1000 upward."""
    first = list(range(100, 100 + min(n, 850)))
    return first + list(range(1000, 1000 + max(0, n - 850)))


def image_folder(image_id: int) -> str:
    """``01`` for 0100-0199, ..., ``09`` for 0900-0999, ``10`` for 1000-1099."""
    return f"{image_id // 100:02d}"


def background_ids(n: int) -> list[int]:
    """Background numbers (``pcdb0002`` ...), as the real set starts at 2."""
    return list(range(2, 2 + n))


def quirk_names(quirks: QuirkConfig = QuirkConfig()) -> list[str]:
    return [f.name for f in fields(quirks)]


@dataclass
class ImagePlan:
    image_id: int
    object_id: int
    family: str
    object_name: str
    background: int              # background number (pcdbNNNN)
    pointcloud: bool
    quirks: tuple = ()


def _check_weights(shapes: ShapeConfig) -> dict:
    weights, fams = dict(shapes.family_weights), [f for f, _ in shapes.families]
    unknown = sorted(set(weights) - set(fams))
    if unknown:
        raise ValueError(f"ShapeConfig.family_weights names no family of ShapeConfig.families: {unknown}")
    bad = {f: w for f, w in weights.items() if not 0.0 <= w <= 1.0}
    if bad:
        raise ValueError(f"ShapeConfig.family_weights must lie in [0, 1] (a share of each turn): {bad}")
    if all(weights.get(f, 1.0) == 0.0 for f in fams):
        raise ValueError("ShapeConfig.family_weights gives every family weight 0: no image could be planned")
    return weights


def _objects(rng, images: int, shapes: ShapeConfig) -> list[ImagePlan]:
    """The rotation of families: each turn kept with its family's weight (one draw), then the
    object's name and its run of consecutive images."""
    weights = _check_weights(shapes)
    names_of = dict(shapes.families)
    fams = list(names_of)
    runs = np.array([r for r, _ in shapes.images_per_object])
    run_p = np.array([n for _, n in shapes.images_per_object], float) / sum(n for _, n in shapes.images_per_object)
    ids = image_ids(images)
    plan: list[ImagePlan] = []
    oid, k, order = 0, 0, []
    while k < images:
        if not order:
            order = list(rng.permutation(fams))
        fam = str(order.pop())
        w = weights.get(fam, 1.0)
        if w < 1.0 and rng.random() >= w:                           # this turn goes to the next family
            continue
        names = names_of[fam]
        name = names[int(rng.integers(len(names)))]
        run = int(rng.choice(runs, p=run_p))
        for _ in range(min(run, images - k)):
            plan.append(ImagePlan(ids[k], oid, fam, name, 0, False))
            k += 1
        oid += 1
    return plan


def make_plan(images: int, seed: int, pointclouds: int, backgrounds: int,
              shapes: ShapeConfig = ShapeConfig(), quirks: QuirkConfig = QuirkConfig()) -> list[ImagePlan]:
    """Which object, background, point cloud and quirks each image gets (deterministic)."""
    if images < 1 or backgrounds < 1:
        raise ValueError("need at least one image and one background")
    rng = np.random.default_rng([seed, 7_000_001])
    plan = _objects(rng, images, shapes)
    bgs = background_ids(backgrounds)
    for i, p in enumerate(plan):                                    # sessions: contiguous blocks
        p.background = bgs[min(backgrounds - 1, i * backgrounds // images)]
    npc = max(0, min(pointclouds, images))
    if npc:                                                         # point clouds spread evenly
        for i in np.unique(np.round(np.linspace(0, images - 1, npc)).astype(int)):
            plan[i].pointcloud = True
    chosen = {p.image_id: [] for p in plan}
    for q in quirk_names(quirks):                                   # at least one of each from 10 images up
        rate = getattr(quirks, q)
        count = int(round(rate * images)) if images >= 10 else 0
        count = max(count, 1) if images >= 10 else 0
        for i in rng.choice(images, size=count, replace=False):
            chosen[plan[int(i)].image_id].append(q)
    for p in plan:
        p.quirks = tuple(chosen[p.image_id])
    return plan
