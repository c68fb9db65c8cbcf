"""Instance association: whether a view of an object (a local object) and a graph node of the same label are
one object, and how well they fit. Merging (``graph.scene_graph``) asks once per view and once per grown node.

A local object is another view of a global node of the same label when, with occupancy measured on a
5 cm voxel grid over *every* point of each view (not the bounded sample kept for memory), any of these holds:

1. **overlap**: at least 10 % of the smaller cloud's voxels are occupied by the other
   (ConceptGraphs-style);
2. **proximity**: the centroids lie within 0.25 m of each other;
3. **contact of compatible parts**: the clouds touch (at least 3 voxels of the smaller cloud,
   or all of it when it has fewer, are face-, edge- or corner-neighbours of the other's
   voxels, i.e. a gap under 5 cm always counts and up to ~10 cm may) *and* the parts fit one
   object: their vertical extents overlap by at least half of the shorter one (two faces of
   one fridge, seen from two sides), or their horizontal (x-z) footprints overlap by at least
   half of the smaller one's 5 cm cells (the lower and the upper part of one face, seen from
   near and far);
4. **containment**: at least 90 % of the smaller cloud's voxels lie inside the other's
   bounding box (padded by one voxel): a sliver of a face the earlier views missed, or a full
   view of what was only a sliver;
5. **stacked parts**: their footprints overlap by at least half of the smaller one's cells and
   the vertical gap between them is at most the shorter part's own height and at most 0.5 m
   (the lower and upper part of a fridge door with the middle occluded by a counter; a mug on
   the shelf 25 cm above a 10 cm mug is not one).

Rules 3-5 and the fusion of ``graph.scene_graph`` are what hold tall objects together: partial views at different
heights, or of perpendicular faces, share few voxels and have centroids a metre apart, but they
touch, or one lies in the other's box. Over the benchmark's 360 oracle episodes
(``benchmarks/reports/association.md``) the duplicate rate (nodes per true instance - 1) fell
from 0.147 to 0.022; the share of nodes holding two true instances rose from 0.7 % to 1.5 %.
Two same-label objects that do not touch (stools side by side, mugs 30 cm apart, a mug on the
shelf above another) stay two nodes; two that touch and fit become one (the merged pairs in the
benchmark's constrained episodes all have boxes within 5 cm: vases side by side on a counter, a
butter knife against a knife, two chairs whose boxes meet): geometry alone can't tell them apart,
which is what the optional visual embedding is for. When both carry an embedding, the embeddings
must also agree (cosine >= 0.75).
"""

from __future__ import annotations

import math

import numpy as np

from hsgon_local.graph.points import (
    VOXEL,
    PointCloud,
    extents_touch,
    footprint_keys,
    footprints_touch,
    interval_overlap,
    voxel_cells,
    voxel_contact,
    voxel_overlap,
)

OBJECT_MATCH_OVERLAP = 0.1
OBJECT_MATCH_DISTANCE = 0.25
OBJECT_MATCH_COSINE = 0.75
CONTACT_MIN_VOXELS = 3  # touching voxels needed for rule 3 (fewer when the smaller cloud is smaller than that)
CONTACT_VERTICAL_OVERLAP = 0.5  # share of the shorter vertical extent the two must share (rule 3)
CONTACT_FOOTPRINT_OVERLAP = 0.5  # or: share of the smaller x-z footprint the two must share (rule 3)
CONTAINED_SHARE = 0.9  # share of the smaller cloud's voxels inside the other's box (rule 4)
STACKED_MAX_GAP = 0.5  # metres: the most a stacked part may float above the other (rule 5)


def association_score(node: PointCloud, local: PointCloud) -> float | None:
    """How well a local view fits a same-label node (higher is better), or None when no rule of the
    module docstring says they are one object."""
    distance = math.dist(node.position, local.position)
    proximity = max(0.0, 1.0 - distance / OBJECT_MATCH_DISTANCE)
    overlap = 0.0
    if extents_touch(node.extent, local.extent):  # padded by a voxel: else no overlap, contact or containment
        overlap = voxel_overlap(node.voxels, local.voxels)
        if overlap >= OBJECT_MATCH_OVERLAP or distance <= OBJECT_MATCH_DISTANCE:
            return overlap + proximity
        smaller = min(len(node.voxels), len(local.voxels))
        touching = voxel_contact(node.voxels, local.voxels)
        if touching >= min(CONTACT_MIN_VOXELS, smaller) and _parts_fit(node, local):
            return overlap + touching / smaller
        contained = _contained_share(node, local)
        if contained >= CONTAINED_SHARE:
            return overlap + contained
    elif distance <= OBJECT_MATCH_DISTANCE:
        return proximity
    if footprints_touch(node.extent, local.extent) and _stacked(node.vertical, local.vertical):
        footprint = voxel_overlap(footprint_keys(node.voxels), footprint_keys(local.voxels))
        if footprint >= CONTACT_FOOTPRINT_OVERLAP:
            return overlap + footprint
    return None


def _stacked(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether one height interval sits above the other with a gap no taller than the shorter part (<= 0.5 m)."""
    gap = max(a[0], b[0]) - min(a[1], b[1])
    return gap <= min(a[1] - a[0], b[1] - b[0], STACKED_MAX_GAP)


def _contained_share(a: PointCloud, b: PointCloud) -> float:
    """Share of the smaller cloud's voxel centres inside the larger cloud's padded bounding box."""
    small, large = (a, b) if len(a.voxels) <= len(b.voxels) else (b, a)
    if len(small.voxels) == 0:
        return 0.0
    centres = (voxel_cells(small.voxels) + 0.5) * VOXEL
    low, high = np.asarray(large.extent[0]), np.asarray(large.extent[1])
    return float(np.mean(np.all((centres >= low) & (centres <= high), axis=1)))


def _parts_fit(a: PointCloud, b: PointCloud) -> bool:
    """Whether two touching clouds can be parts of one object: they span the same heights, or one
    stands on the other's footprint."""
    if interval_overlap(a.vertical, b.vertical) >= CONTACT_VERTICAL_OVERLAP:
        return True
    return voxel_overlap(footprint_keys(a.voxels), footprint_keys(b.voxels)) >= CONTACT_FOOTPRINT_OVERLAP
