"""Propose a marker map: which rig vertex each capture marker sits on (issue 3 §8).

Given a capture's neutral marker positions and the rig's neutral mesh (both in mm), the
markers are brought onto the rig by a similarity transform and each marker gets its
nearest candidate vertex. The user checks the resulting CSV.

- **With named correspondences** (at least 3 ``label -> vertex``): Umeyama similarity
  (rotation, translation, uniform scale) from those markers to their vertices, then a few
  ICP refinements of all face markers to the surface with the correspondences kept as
  fixed pairs.
- **Without**: an automatic coarse alignment. The marker patch's normal is its
  least-spread principal axis. At ``n_seeds`` points spread over the candidate surface,
  the patch is placed with that normal along the surface normal (both signs) and spun
  about it in 30° steps; each candidate gets a short rigid trimmed ICP (scale fixed to
  ``scale``, default 1: units are reconciled upstream); the best ``n_refine`` are
  refined fully and the lowest cost wins. The cost is the trimmed
  RMS marker-to-vertex distance plus the RMS of how far markers sit *inside* the surface
  (along the vertex normals), which tells the face's front from the inside of the mask;
  distances are counted from ``marker_offset_mm`` outside the skin.
  The report gives the runner-up's cost so an ambiguous fit is visible.
- **The up/front prior** (both ways): a symmetric face fits a generic head more than one
  way, and the lowest cost can be upside down (Facial-Sing on ICT). The capture's own front
  and up come from its markers (:func:`capture_axes`: the face patch bulges to the front,
  the head markers sit above or behind the face); the rig's are given (``rig_up``,
  ``rig_front``, default +Y and +Z, the OBJ/glTF convention of ICT and the demo). A fit
  agrees with the prior when both turned axes are within ``prior_max_deg`` (60°) of the
  rig's. When the lowest-cost automatic fit does not, the search is run again among the
  orientations that do (adding starts with the capture's axes turned onto the rig's) and
  the best of those is kept; a fit that agrees is never replaced, so the demo maps as it
  did. ``report["warnings"]`` says so when the kept fit costs more than one against the
  prior, when none agrees, when the runner-up is within ``ambiguous_ratio`` of the cost,
  or when the correspondences themselves go against it.

Head markers (``head_labels``, or labels matching ``root`` / ``head`` but not
``forehead``) are left out of the fit and get the role ``head``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from lsfcorpus.errors import InputError
from lsfcorpus.io.markers import Markers
from lsfcorpus.io.mesh import vertex_normals
from lsfcorpus.synthesis.headframe import RIGID_SPREAD_MM, rigidity_check
from lsfcorpus.synthesis.neutral import NeutralTake, neutral_reference
from lsfcorpus.synthesis.stabilise import choose_rigid_markers, fill_gaps, kabsch, stabilise

__all__ = [
    "ALIGNMENT_ROW",
    "HEAD_INSIDE_MM",
    "HEAD_PATTERN",
    "REPORT_COLUMNS",
    "TakeMap",
    "capture_axes",
    "largest_component",
    "map_take",
    "propose_marker_map",
]

#: Labels matching this are head (rigid) markers unless ``head_labels`` is given.
HEAD_PATTERN = re.compile(r"root|(?<!fore)head", re.IGNORECASE)


def largest_component(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Vertices of the largest edge-connected component of the mesh (sorted).

    The default marker candidates: in a head rig that is the skin, while eyeballs,
    eyelashes, teeth and tongue are separate components a marker must not snap onto.
    """
    f = np.asarray(faces, dtype=np.int64)
    adj = sp.coo_matrix((np.ones(f.size), (f.ravel(), np.roll(f, 1, axis=1).ravel())),
                        shape=(n_vertices, n_vertices))
    _, lab = connected_components(adj, directed=False)
    used = np.zeros(n_vertices, dtype=bool)
    used[f.ravel()] = True
    counts = np.bincount(lab[used], minlength=lab.max() + 1)
    return np.nonzero((lab == int(np.argmax(counts))) & used)[0].astype(np.int64)


def _principal_axes(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = x.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((x - c).T))
    axes = vecs[:, ::-1].T  # rows: decreasing variance
    if np.linalg.det(axes) < 0:
        axes[2] = -axes[2]
    return c, axes


def _farthest(points: np.ndarray, k: int) -> np.ndarray:
    """k indices spread over ``points`` by farthest-point sampling (from the first point)."""
    k = min(k, len(points))
    chosen = [0]
    dist = np.linalg.norm(points - points[0], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen, dtype=np.int64)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about the unit ``axis`` (Rodrigues)."""
    return _axis_angles((np.asarray(axis, float) / np.linalg.norm(axis) * angle)[None])[0]


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` onto direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    c = float(a @ b)
    axis = np.cross(a, b)
    if np.linalg.norm(axis) < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return _axis_angle(perp, np.pi)
    return _axis_angle(axis, float(np.arccos(np.clip(c, -1.0, 1.0))))


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def capture_axes(face_mm: np.ndarray, head_mm: np.ndarray | None) -> tuple[np.ndarray,
                                                                             np.ndarray | None]:
    """The capture's front and up directions, from its markers alone (unit vectors).

    Front: the face patch's least-spread axis, signed so the patch bulges towards it (a
    quadric fitted along that axis opens backwards: the nose and mouth stand out from the
    cheeks). Up: from the face markers' centroid to the head markers' centroid (head
    markers sit above or behind the face), made orthogonal to front; ``None`` without head
    markers or when they lie straight behind the face.
    """
    cp, ap = _principal_axes(face_mm)
    x = face_mm - cp
    u, v, h = x @ ap[0], x @ ap[1], x @ ap[2]
    A = np.column_stack([u**2, v**2, u * v, u, v, np.ones_like(u)])
    coef, *_ = np.linalg.lstsq(A, h, rcond=None)
    front = ap[2] if coef[0] + coef[1] < 0 else -ap[2]
    up = None
    if head_mm is not None and len(head_mm):
        d = np.mean(head_mm, axis=0) - cp
        d = d - (d @ front) * front
        if np.linalg.norm(d) > 1e-6 * max(1.0, float(np.linalg.norm(x, axis=1).max())):
            up = _unit(d)
    return front, up


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(_unit(a) @ _unit(b), -1.0, 1.0))))


def _frame(front: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Rows: front, up (orthogonalised), right-handed third axis."""
    f = _unit(front)
    u = _unit(up - (up @ f) * f)
    return np.vstack([f, u, np.cross(f, u)])


class _Surface:
    """Candidate vertices with a KD-tree and normals."""

    def __init__(self, vertices: np.ndarray, normals: np.ndarray, cand: np.ndarray):
        self.cand = cand
        self.points = vertices[cand]
        self.normals = normals[cand]
        self.tree = cKDTree(self.points)

    def match(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, index into cand, signed distance along the normal) per point."""
        d, j = self.tree.query(p)
        signed = np.sum((p - self.points[j]) * self.normals[j], axis=1)
        return d, j, signed


def _cost(d: np.ndarray, signed: np.ndarray, trim: float, offset: float) -> np.ndarray:
    """Trimmed RMS of |distance − offset| plus the RMS depth of markers inside the skin, per
    row of (candidates, markers) distances."""
    e = np.abs(d - offset)
    keep = np.sort(e, axis=-1)[..., : max(3, int(np.ceil(trim * e.shape[-1])))]
    inside = np.minimum(signed, 0.0)
    return np.sqrt(np.mean(keep**2, axis=-1)) + np.sqrt(np.mean(inside**2, axis=-1))


def _axis_angles(w: np.ndarray) -> np.ndarray:
    """Rotations (n, 3, 3) by the rotation vectors ``w`` (n, 3) (Rodrigues; 0 gives I)."""
    angle = np.linalg.norm(w, axis=1)
    k = w / np.where(angle > 1e-12, angle, 1.0)[:, None]
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K -= K.transpose(0, 2, 1)
    sin = np.where(angle > 1e-12, np.sin(angle), 0.0)[:, None, None]
    cos = np.where(angle > 1e-12, 1 - np.cos(angle), 0.0)[:, None, None]
    return np.eye(3) + sin * K + cos * (K @ K)


def _icp_rigid(
    p: np.ndarray, surf: _Surface, scale: float, R: np.ndarray, t: np.ndarray, *,
    n_iter: int, trim: float, offset: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rigid trimmed point-to-plane ICP of markers ``p`` (m, 3) from many starts at once
    (rotations R (n, 3, 3), translations t (n, 3)); returns the fitted (R, t, cost).

    Point-to-plane steps (linearised rotation, the vertex normals as planes, markers
    ``offset`` mm outside them), which slide along smooth skin where point-to-point ICP
    stalls: per start, the least squares over its kept (closest ``trim``) markers; a start
    stops once no marker moves by 1e-4 mm.
    """
    R, t = np.array(R, dtype=float), np.array(t, dtype=float)
    sp_ = scale * p
    active = np.arange(len(R))
    for _ in range(n_iter):
        if not active.size:
            break
        q = np.einsum("mj,nij->nmi", sp_, R[active]) + t[active, None]
        d, j = surf.tree.query(q.reshape(-1, 3))
        d, j = d.reshape(q.shape[:2]), j.reshape(q.shape[:2])
        w = d <= np.quantile(d, trim, axis=1, keepdims=True)
        nk = surf.normals[j]
        r = np.sum((q - surf.points[j]) * nk, axis=2) - offset
        A = np.concatenate([np.cross(q, nk), nk], axis=2) * w[..., None]  # d r / d (ω, τ)
        # Least squares per start over its kept markers (normal equations; min-norm when
        # a direction is unobserved).
        sol = np.einsum("nij,nj->ni", np.linalg.pinv(np.einsum("nmi,nmj->nij", A, A),
                                                     rcond=1e-13, hermitian=True),
                        -np.einsum("nmi,nm->ni", A, r))
        Rw = _axis_angles(sol[:, :3])
        R_new = Rw @ R[active]
        t_new = np.einsum("nij,nj->ni", Rw, t[active]) + sol[:, 3:]
        moved = np.abs(np.einsum("mj,nij->nmi", sp_, R_new) + t_new[:, None] - q)
        R[active], t[active] = R_new, t_new
        active = active[moved.max(axis=(1, 2)) >= 1e-4]
    q = np.einsum("mj,nij->nmi", sp_, R) + t[:, None]
    d, j = surf.tree.query(q.reshape(-1, 3))
    d, j = d.reshape(q.shape[:2]), j.reshape(q.shape[:2])
    signed = np.sum((q - surf.points[j]) * surf.normals[j], axis=2)
    return R, t, _cost(d, signed, trim, offset)


def _icp_scaled(
    p: np.ndarray, surf: _Surface, scale: float, R: np.ndarray, t: np.ndarray, *,
    n_iter: int, trim: float, anchors: tuple[np.ndarray, np.ndarray] | None = None,
    offset: float = 0.0,
) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Trimmed point-to-point ICP with scale (Umeyama steps), optionally with fixed anchor
    pairs; returns (scale, R, t, cost)."""
    for _ in range(n_iter):
        q = scale * p @ R.T + t
        d, j, _ = surf.match(q)
        keep = d <= np.quantile(d, trim)
        src, dst = p[keep], surf.points[j[keep]]
        if anchors is not None:
            src = np.vstack([src, anchors[0]])
            dst = np.vstack([dst, anchors[1]])
        R_new, t_new, s_new = (a[0] for a in kabsch(src[None], dst, with_scale=True))
        s_new = float(s_new)
        moved = np.max(np.abs((s_new * p @ R_new.T + t_new) - q))
        scale, R, t = s_new, R_new, t_new
        if moved < 1e-4:
            break
    q = scale * p @ R.T + t
    d, _, signed = surf.match(q)
    return scale, R, t, float(_cost(d, signed, trim, offset))


def _prior_angles(R: np.ndarray, axes_c: tuple[np.ndarray, np.ndarray | None],
                  prior: np.ndarray | None) -> tuple[float | None, float | None]:
    """(up, front) angles in degrees between the capture's axes turned by R and the rig's."""
    if prior is None:
        return None, None
    front_c, up_c = axes_c
    up = None if up_c is None else _angle_deg(R @ up_c, prior[1])
    return up, _angle_deg(R @ front_c, prior[0])


def _prior_ok(up_deg: float | None, front_deg: float | None, max_deg: float) -> bool:
    return (up_deg is None or up_deg <= max_deg) and (front_deg is None or front_deg <= max_deg)


def _violation(up_deg: float | None, front_deg: float | None) -> str:
    up = "" if up_deg is None else f"head markers {up_deg:.0f}° from the rig's up, "
    return f"{up}face {front_deg:.0f}° from the rig's front"


def _same_pose(a: tuple, b: tuple) -> bool:
    """Candidates (cost, s, R, t) within 10° and 10 mm of each other."""
    turn = np.degrees(np.arccos(np.clip((np.trace(a[2].T @ b[2]) - 1) / 2, -1, 1)))
    return bool(turn <= 10 and np.linalg.norm(a[3] - b[3]) <= 10)


def _automatic_fit(
    Pf: np.ndarray, axes_c: tuple[np.ndarray, np.ndarray | None], surf: _Surface, *,
    scale: float, trim: float, icp_iter: int, n_seeds: int, n_refine: int, offset: float,
    estimate_scale: bool, prior: np.ndarray | None, prior_max_deg: float,
    ambiguous_ratio: float,
) -> tuple[float, np.ndarray, np.ndarray, float, dict[str, Any]]:
    """Coarse search from seeds, ICP refinement and the up/front prior (module docstring).

    Kept in one piece: its steps share the candidate list through two small closures
    (coarse fits, refinement), and the report it returns is built along the way.
    """
    cp, ap = _principal_axes(Pf)
    seeds = _farthest(surf.points, n_seeds)

    def fits(starts: list[tuple[np.ndarray, np.ndarray]], n_iter: int) -> list[tuple]:
        """(cost, scale, R, t) of the rigid ICP from every start, cheapest first."""
        if not starts:
            return []
        R, t, cost = _icp_rigid(Pf, surf, scale, np.array([s[0] for s in starts]),
                                np.array([s[1] for s in starts]), n_iter=n_iter, trim=trim,
                                offset=offset)
        return [(float(cost[i]), scale, R[i], t[i]) for i in np.argsort(cost, kind="stable")]

    def coarse_fits(starts: list[tuple[np.ndarray, np.ndarray]]) -> list[tuple]:
        return fits(starts, 8)

    def refine(cands: list[tuple]) -> list[tuple]:
        return fits([(c[2], c[3]) for c in cands], icp_iter)

    # The marker patch's normal is its least-spread principal axis. Candidates: at seed
    # points spread over the surface (farthest-point sampling), that normal turned onto
    # the surface normal (either sign) and spun about it in 30° steps.
    starts = []
    for k in seeds:
        nk = surf.normals[k]
        if not np.any(nk):
            continue
        for sign in (1.0, -1.0):
            R_align = _rotation_between(sign * ap[2], nk)
            for psi in np.radians(np.arange(0, 360, 30)):
                R0 = _axis_angle(nk, psi) @ R_align
                starts.append((R0, surf.points[k] - scale * R0 @ cp))
    coarse = coarse_fits(starts)
    best = refine(coarse[:n_refine])
    angles = [_prior_angles(c[2], axes_c, prior) for c in best]
    ok = [prior is None or _prior_ok(*a, prior_max_deg) for a in angles]
    warnings: list[str] = []
    pool, chosen = best, best[0]
    if prior is not None and not ok[0]:
        # The lowest cost is turned against the prior: search again among orientations
        # that agree with it, adding starts with the capture's front and up turned onto
        # the rig's (tilted by up to 20°) at the front-facing seeds.
        front_c, up_c = axes_c
        R_prior = prior.T @ _frame(front_c, up_c if up_c is not None else
                                   np.cross(front_c, ap[0]))
        extra = []
        # Without head markers the capture's up is unknown: spin about the front instead.
        turns = ([(ax, tilt) for ax in (prior[1], prior[2])
                  for tilt in np.radians([-20.0, 0.0, 20.0])] if up_c is not None else
                 [(prior[0], psi) for psi in np.radians(np.arange(0, 360, 30))])
        for k in seeds[surf.normals[seeds] @ prior[0] > 0.5]:
            for ax, angle in turns:
                R0 = _axis_angle(ax, angle) @ R_prior
                extra.append((R0, surf.points[k] - scale * R0 @ cp))
        agree = [c for c in coarse_fits(extra) + coarse
                 if _prior_ok(*_prior_angles(c[2], axes_c, prior), prior_max_deg)]
        agree.sort(key=lambda c: c[0])
        fitted = [c for c in refine(agree[:n_refine])
                  if _prior_ok(*_prior_angles(c[2], axes_c, prior), prior_max_deg)]
        if fitted:
            chosen = fitted[0]
            pool = sorted(fitted + best, key=lambda c: c[0])
        else:
            warnings.append("no fit agrees with the up/front prior: the best has "
                            + _violation(*angles[0]))
    cost, s, R, t = chosen
    against = [c[0] for c, a in zip(best, angles, strict=True)
               if c[0] < cost and not _prior_ok(*a, prior_max_deg)]
    if chosen is not best[0] and against:
        warnings.append(
            f"the lowest-cost fit (cost {against[0]:.2f}) is turned against the up/front "
            f"prior ({_violation(*angles[0])}); kept the best fit that agrees with it "
            f"(cost {cost:.2f}): look at the picture")
    # Runner-up: the best other candidate, not the same pose, costing no less (a lower one is
    # against the prior: cost_against_prior).
    runner = next((c for c in pool if c is not chosen and c[0] >= cost
                   and not _same_pose(c, chosen)), None)
    if estimate_scale:
        s, R, t, cost = _icp_scaled(Pf, surf, s, R, t, n_iter=icp_iter, trim=trim,
                                    offset=offset)
    up_deg, front_deg = _prior_angles(R, axes_c, prior)
    if runner is not None and runner[0] <= ambiguous_ratio * cost:
        warnings.append(
            f"ambiguous fit: a different orientation scores nearly as well (cost "
            f"{runner[0]:.2f} against {cost:.2f}): look at the picture")
    return s, R, t, cost, dict(
        method="automatic", n_candidates=len(coarse),
        runner_up_cost=None if runner is None else float(runner[0]),
        cost_against_prior=float(against[0]) if against else None,
        up_angle_deg=up_deg, front_angle_deg=front_deg,
        prior_ok=None if prior is None else _prior_ok(up_deg, front_deg, prior_max_deg),
        warnings=warnings)


def propose_marker_map(
    neutral_markers: np.ndarray,
    labels: Sequence[str],
    rig_neutral: np.ndarray,
    rig_faces: np.ndarray,
    *,
    correspondences: Mapping[str, int] | None = None,
    head_labels: Sequence[str] | None = None,
    candidate_vertices: np.ndarray | None = None,
    scale: float = 1.0,
    estimate_scale: bool = False,
    marker_offset_mm: float = 0.0,
    trim: float = 0.8,
    icp_iter: int = 40,
    n_seeds: int = 64,
    n_refine: int = 16,
    far_mm: float = 10.0,
    rig_up: Sequence[float] | None = (0.0, 1.0, 0.0),
    rig_front: Sequence[float] | None = (0.0, 0.0, 1.0),
    prior_max_deg: float = 60.0,
    ambiguous_ratio: float = 1.15,
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Propose a marker-to-vertex map (module docstring).

    Parameters
    ----------
    neutral_markers : ndarray, shape (m, 3)
        The capture's neutral marker positions, mm (e.g. a stabilised neutral reference).
    labels : sequence of str, length m
        Marker labels.
    rig_neutral : ndarray, shape (n, 3)
        Rig neutral vertices, mm.
    rig_faces : ndarray of int, shape (k, 3)
        Rig triangles.
    correspondences : mapping label -> vertex, optional
        Named correspondences (at least 3 when given).
    head_labels : sequence of str, optional
        Head markers; default: labels matching :data:`HEAD_PATTERN`.
    candidate_vertices : ndarray of int, optional
        Vertices a marker may land on (e.g. the outer skin of the face); default the
        largest connected component of the mesh (:func:`largest_component`).
    scale : float
        Scale of the automatic alignment (capture mm to rig mm).
    estimate_scale : bool
        Automatic alignment: finish with a similarity ICP that also fits the scale. Off by
        default: a one-sided marker-to-surface fit is biased towards shrinking (on
        Facial-Sing → ICT it gives 0.99 with ``trim=0.8`` but 0.92 with ``trim=1``); the
        RBF retargeting absorbs the remaining size difference anyway.
    marker_offset_mm : float
        How far marker centres sit outside the skin (marker radius plus base), mm. The
        automatic fit places the markers that far out along the normals.
    trim : float
        Fraction of markers kept (closest) in each ICP fit and in the cost.
    icp_iter : int
        ICP iterations of each refined candidate.
    n_seeds, n_refine : int
        Automatic alignment: seed points on the candidate surface, and how many of the
        24 × ``n_seeds`` coarse candidates are refined.
    far_mm : float
        Markers farther than this from their vertex are listed in the report.
    rig_up, rig_front : 3 floats or None
        The rig's up and front (the face's outward) directions for the up/front prior;
        either ``None``: no prior.
    prior_max_deg : float
        Largest angle between the capture's up (front), turned onto the rig, and the rig's.
    ambiguous_ratio : float
        A runner-up of a different pose costing at most this times the cost is a warning.

    Returns
    -------
    rows : DataFrame
        Columns ``marker, vertex, role, distance_mm`` (``role`` ``face`` or ``head``), in
        the order of ``labels``; the first three are the marker-map CSV.
    report : dict
        ``method``, ``scale``, ``rotation``, ``translation``, ``rms_mm``,
        ``median_mm``, ``max_mm`` (face markers), ``cost``, ``runner_up_cost``
        (automatic only), ``duplicates`` (vertex -> labels sharing it), ``far``
        (labels farther than ``far_mm``), ``up_angle_deg`` and ``front_angle_deg`` (the
        fit against the rig's axes; up ``None`` without head markers), ``prior_ok``
        (``None`` without a prior), ``cost_against_prior`` (automatic: the lowest cost of a
        fit against the prior, when it is lower than the kept one), ``warnings`` (list of
        str).

    Raises
    ------
    InputError
        Non-finite markers, unknown labels or vertices in the correspondences, fewer than
        3 correspondences, or fewer than 3 face markers.
    """
    P = np.asarray(neutral_markers, dtype=np.float64)
    labels = [str(x) for x in labels]
    V = np.asarray(rig_neutral, dtype=np.float64)
    F = np.asarray(rig_faces, dtype=np.int64)
    head = _head_mask(P, labels, head_labels)
    face = ~head
    cand = (largest_component(F, V.shape[0]) if candidate_vertices is None
            else np.unique(np.asarray(candidate_vertices, dtype=np.int64)))
    if cand.size < 3 or cand.min() < 0 or cand.max() >= V.shape[0]:
        raise InputError(None, "candidate_vertices",
                         f"need >= 3 vertex indices in 0..{V.shape[0] - 1}",
                         "give vertices of the rig's skin")
    surf = _Surface(V, vertex_normals(V, F, outward=True, isolated="zero"), cand)
    Pf = P[face]
    prior = _rig_prior(rig_up, rig_front)
    axes_c = capture_axes(Pf, P[head] if head.any() else None)
    if correspondences:
        s, R, t, cost, report = _correspondence_fit(
            P, labels, V, surf, axes_c, prior, correspondences, face=face, trim=trim,
            icp_iter=icp_iter, offset=marker_offset_mm, prior_max_deg=prior_max_deg)
    else:
        s, R, t, cost, report = _automatic_fit(
            Pf, axes_c, surf, scale=scale, trim=trim, icp_iter=icp_iter, n_seeds=n_seeds,
            n_refine=n_refine, offset=marker_offset_mm, estimate_scale=estimate_scale,
            prior=prior, prior_max_deg=prior_max_deg, ambiguous_ratio=ambiguous_ratio)
    return _nearest_vertices(P, labels, head, surf, s, R, t, cost, report, far_mm)


def _head_mask(P: np.ndarray, labels: list[str], head_labels: Sequence[str] | None
               ) -> np.ndarray:
    """Check the neutral markers; which of them are head markers (the rest, >= 3, face)."""
    if P.ndim != 2 or P.shape[1] != 3 or len(labels) != P.shape[0]:
        raise ValueError(f"neutral_markers must be (m, 3) with m labels, got {P.shape}, "
                         f"{len(labels)} labels")
    bad = [lab for lab, ok in zip(labels, np.isfinite(P).all(axis=1), strict=True) if not ok]
    if bad:
        raise InputError(None, "neutral markers", f"markers {bad} have no neutral position",
                         "fill the neutral reference or leave those markers out")
    if head_labels is None:
        head = np.array([bool(HEAD_PATTERN.search(lab)) for lab in labels])
    else:
        unknown = sorted(set(head_labels) - set(labels))
        if unknown:
            raise InputError(None, "head_labels", f"unknown markers {unknown}",
                             f"use labels of the capture: {labels}")
        head = np.isin(labels, list(head_labels))
    if (~head).sum() < 3:
        raise InputError(None, "markers", f"only {int((~head).sum())} face markers",
                         "a marker map needs at least 3 face markers")
    return head


def _rig_prior(rig_up: Sequence[float] | None, rig_front: Sequence[float] | None
               ) -> np.ndarray | None:
    """The rig's up/front frame of the orientation prior (None: no prior)."""
    if rig_up is None or rig_front is None:
        return None
    fr, up = np.asarray(rig_front, np.float64), np.asarray(rig_up, np.float64)
    if fr.shape != (3,) or up.shape != (3,) or not 30 <= _angle_deg(fr, up) <= 150 \
            or not (np.any(fr) and np.any(up)):
        raise InputError(None, "rig_up/rig_front", f"{up.tolist()} and {fr.tolist()} are "
                         "not two non-zero, roughly perpendicular 3-vectors",
                         "give the rig's up and front axes, e.g. +y and +z")
    return _frame(fr, up)


def _correspondence_fit(
    P: np.ndarray, labels: list[str], V: np.ndarray, surf: _Surface,
    axes_c: tuple[np.ndarray, np.ndarray | None], prior: np.ndarray | None,
    correspondences: Mapping[str, int], *, face: np.ndarray, trim: float, icp_iter: int,
    offset: float, prior_max_deg: float,
) -> tuple[float, np.ndarray, np.ndarray, float, dict[str, Any]]:
    """Similarity fit from named marker-vertex pairs, refined by ICP keeping them fixed;
    returns (scale, R, t, cost, report)."""
    idx = {lab: i for i, lab in enumerate(labels)}
    unknown = sorted(set(correspondences) - set(idx))
    if unknown:
        raise InputError(None, "correspondences", f"unknown markers {unknown}",
                         f"use labels of the capture: {labels}")
    vtx = np.array([int(v) for v in correspondences.values()], dtype=np.int64)
    if (vtx < 0).any() or (vtx >= V.shape[0]).any():
        raise InputError(None, "correspondences",
                         f"vertex indices must be in 0..{V.shape[0] - 1}",
                         "give 0-based vertex indices of the rig")
    if len(vtx) < 3:
        raise InputError(None, "correspondences", f"{len(vtx)} correspondences given",
                         "name at least 3 (e.g. nose tip, chin, both mouth corners)")
    src = P[[idx[lab] for lab in correspondences]]
    dst = V[vtx]
    R, t, s = (a[0] for a in kabsch(src[None], dst, with_scale=True))
    s, R, t, cost = _icp_scaled(P[face], surf, float(s), R, t, n_iter=icp_iter, trim=trim,
                                anchors=(src, dst), offset=offset)
    up_deg, front_deg = _prior_angles(R, axes_c, prior)
    ok = None if prior is None else _prior_ok(up_deg, front_deg, prior_max_deg)
    report = dict(method="correspondences", n_correspondences=len(vtx), up_angle_deg=up_deg,
                  front_angle_deg=front_deg, prior_ok=ok,
                  warnings=[] if ok in (True, None) else [
                      "the correspondences give an orientation against the up/front "
                      "prior: " + _violation(up_deg, front_deg)])
    return s, R, t, cost, report


def _nearest_vertices(
    P: np.ndarray, labels: list[str], head: np.ndarray, surf: _Surface, s: float,
    R: np.ndarray, t: np.ndarray, cost: float, report: dict[str, Any], far_mm: float,
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Each aligned marker's nearest candidate vertex (the map rows) and the fit report."""
    face = ~head
    Q = s * P @ R.T + t
    d, j, signed = surf.match(Q)
    vertex = surf.cand[j]
    rows = pd.DataFrame({
        "marker": labels,
        "vertex": vertex.astype(np.int64),
        "role": np.where(head, "head", "face"),
        "distance_mm": d,
    })
    df = d[face]
    dup: dict[int, list[str]] = {}
    for lab, v in zip(labels, vertex, strict=True):
        dup.setdefault(int(v), []).append(lab)
    report = dict(report)
    report.update(
        scale=float(s), rotation=R.tolist(), translation=t.tolist(), cost=float(cost),
        rms_mm=float(np.sqrt(np.mean(df**2))), median_mm=float(np.median(df)),
        max_mm=float(np.max(df)),
        duplicates={v: labs for v, labs in dup.items() if len(labs) > 1},
        far=[lab for lab, dd in zip(labels, d, strict=True) if dd > far_mm],
        inside_mm=float(np.sqrt(np.mean(np.minimum(signed[face], 0.0) ** 2))),
    )
    return rows, report


#: A head marker (on a headband or the skull, never under the skin) this far inside the
#: avatar (mm, along the vertex normal) means the whole fit is wrong, not the marker.
HEAD_INSIDE_MM = 10.0

#: The ``marker`` of the check table's rows that carry the alignment's warnings.
ALIGNMENT_ROW = "(alignment)"

#: Columns of the per-marker check table (:func:`map_take`, README "Marker map").
REPORT_COLUMNS = [
    "marker", "vertex", "role", "distance_mm", "height_mm", "seen_fraction",
    "rigid_spread_mm", "rigid", "check",
]


@dataclass(frozen=True, eq=False)
class TakeMap:
    """A proposed marker map for one take, with what is needed to check it.

    Attributes
    ----------
    rows : DataFrame
        The marker-map CSV: ``marker, vertex, role, distance_mm, rigid_spread_mm``.
    table : DataFrame
        One row per capture marker (dropped ones included), columns :data:`REPORT_COLUMNS`:
        ``distance_mm`` from the aligned marker centre to its vertex, ``height_mm`` the same
        along the vertex normal (negative: inside the skin), ``seen_fraction`` of the take's
        frames, ``rigid_spread_mm`` and ``rigid`` (head markers, over the take), ``check``
        (``ok`` or what to look at).
    report : dict
        :func:`propose_marker_map`'s report.
    aligned_mm : ndarray, shape (m, 3)
        The mapped markers brought onto the rig (its frame, mm), rows of ``rows``.
    head : list of str
        Head markers.
    non_rigid : list of (str, float)
        Head markers whose spread exceeds ``rigid_spread_mm`` (left out of stabilisation).
    dropped : list of (str, float)
        Markers seen in fewer than ``min_seen`` of the frames, with their seen fraction.
    pose_from : str
        Which frames gave the pose that was aligned.
    """

    rows: pd.DataFrame
    table: pd.DataFrame
    report: dict[str, Any]
    aligned_mm: np.ndarray
    head: list[str]
    non_rigid: list[tuple[str, float]]
    dropped: list[tuple[str, float]]
    pose_from: str


def map_take(
    take: Markers,
    rig_neutral: np.ndarray,
    rig_faces: np.ndarray,
    *,
    frame: int | None = None,
    min_seen: float = 0.5,
    head_labels: Sequence[str] | None = None,
    n_rigid: int = 6,
    rigid_spread_mm: float | None = None,
    correspondences: Mapping[str, int] | None = None,
    marker_offset_mm: float = 3.0,
    far_mm: float = 10.0,
    rig_up: Sequence[float] | None = (0.0, 1.0, 0.0),
    rig_front: Sequence[float] | None = (0.0, 0.0, 1.0),
) -> TakeMap:
    """Propose a marker map from a take: drop rarely seen markers, check the head markers'
    rigidity over the take, stabilise on the rigid ones, take the neutral pose (or
    ``frame``) and align it to the rig (:func:`propose_marker_map`).

    ``head_labels`` default: the ``n_rigid`` least-moving markers
    (:func:`~lsfcorpus.synthesis.stabilise.choose_rigid_markers`). ``rigid_spread_mm``
    default :data:`lsfcorpus.synthesis.headframe.RIGID_SPREAD_MM`. Markers farther than
    ``far_mm`` from their vertex are flagged in ``table.check``. ``rig_up``/``rig_front``:
    the rig's axes for the up/front prior (``None``: no prior). The alignment's warnings
    (``report["warnings"]``) are rows ``(alignment)`` at the end of ``table``.
    """
    limit = RIGID_SPREAD_MM if rigid_spread_mm is None else float(rigid_spread_mm)
    seen_all = 1.0 - np.isnan(take.positions[..., 0]).mean(axis=0)
    seen_of = dict(zip(take.labels, seen_all.tolist(), strict=True))
    dropped = [(lab, f) for lab, f in seen_of.items() if f < min_seen]
    take = take.select([lab for lab, f in seen_of.items() if f >= min_seen])
    labels = list(take.labels)
    if head_labels:
        head = np.array([labels.index(lab) for lab in head_labels if lab in labels], np.int64)
    else:
        head = np.asarray(choose_rigid_markers(take.positions, n=n_rigid), dtype=np.int64)
    rigid, spread = np.ones(head.size, dtype=bool), np.full(head.size, np.nan)
    if head.size >= 3:
        rigid, spread = rigidity_check(take.positions, head, rigid_spread_mm=limit)
    non_rigid = [(labels[i], float(s)) for i, s, k in zip(head, spread, rigid, strict=True)
                 if not k]
    st = stabilise(take.positions, head[rigid] if head.size else None)
    pos = fill_gaps(st.positions, take.rate, 0.1)
    if frame is not None:
        if not 0 <= frame < take.n_frames:
            raise InputError(None, "--frame", f"frame {frame} is outside 0..{take.n_frames - 1}",
                             "give a frame of the take, or leave --frame out")
        pose, how = pos[frame], f"frame {frame}"
    else:
        ref = neutral_reference([NeutralTake(Path(take.path or "take").stem, "other", pos)])
        pose, how = ref.pose, f"neutral pose ({ref.method}, {ref.n_frames} frames)"
    head_names = list(head_labels) if head_labels else [labels[i] for i in head]
    rows, report = propose_marker_map(
        pose, labels, rig_neutral, rig_faces, correspondences=correspondences or None,
        head_labels=head_names, marker_offset_mm=marker_offset_mm, far_mm=far_mm,
        rig_up=rig_up, rig_front=rig_front)
    spread_of = {labels[i]: float(s) for i, s in zip(head, spread, strict=True)}
    rigid_of = {labels[i]: bool(k) for i, k in zip(head, rigid, strict=True)}
    rows["rigid_spread_mm"] = [spread_of.get(lab, np.nan) for lab in rows["marker"]]
    R, t = np.asarray(report["rotation"]), np.asarray(report["translation"])
    aligned = report["scale"] * np.asarray(pose, dtype=np.float64) @ R.T + t
    V = np.asarray(rig_neutral, dtype=np.float64)
    vtx = rows["vertex"].to_numpy(np.int64)
    normals = vertex_normals(V, rig_faces, outward=True, isolated="zero")
    height = np.sum((aligned - V[vtx]) * normals[vtx], axis=1)
    table = _check_table(rows, height, seen_of, rigid_of, dropped, report, limit, far_mm,
                         marker_offset_mm, min_seen)
    return TakeMap(rows=rows, table=table, report=report, aligned_mm=aligned, head=head_names,
                   non_rigid=non_rigid, dropped=dropped, pose_from=how)


def _check_table(rows: pd.DataFrame, height: np.ndarray, seen_of: dict[str, float],
                 rigid_of: dict[str, bool], dropped: list[tuple[str, float]], report: dict,
                 limit: float, far_mm: float, offset_mm: float, min_seen: float) -> pd.DataFrame:
    """The per-marker check table of :class:`TakeMap` (``check``: what to look at)."""
    shared = {lab: [o for o in labs if o != lab]
              for labs in report.get("duplicates", {}).values() for lab in labs}
    checks = []
    for row, h in zip(rows.itertuples(index=False), height, strict=True):
        notes = []
        if row.role == "head":
            if not rigid_of.get(row.marker, True):
                notes.append(f"not rigid (spread > {limit:g} mm): left out of stabilisation")
            if h < -HEAD_INSIDE_MM:
                notes.append(f"{-h:.0f} mm inside the avatar: the alignment is likely wrong "
                             "(upside down or turned)")
        else:
            if row.distance_mm > far_mm:
                notes.append(f"far from the skin (> {far_mm:g} mm): check its vertex")
            if h < -offset_mm:
                notes.append(f"inside the skin (> {offset_mm:g} mm): check the alignment")
            if row.marker in shared:
                notes.append(f"shares its vertex with {', '.join(shared[row.marker])}")
        checks.append("; ".join(notes) or "ok")
    table = pd.DataFrame({
        "marker": rows["marker"],
        "vertex": rows["vertex"].astype("Int64"),
        "role": rows["role"],
        "distance_mm": rows["distance_mm"],
        "height_mm": height,
        "seen_fraction": [seen_of[lab] for lab in rows["marker"]],
        "rigid_spread_mm": rows["rigid_spread_mm"],
        "rigid": pd.array([rigid_of.get(lab) for lab in rows["marker"]], dtype="boolean"),
        "check": checks,
    })
    if dropped:
        gone = pd.DataFrame({
            "marker": [lab for lab, _ in dropped],
            "vertex": pd.array([None] * len(dropped), dtype="Int64"),
            "role": "",
            "seen_fraction": [f for _, f in dropped],
            "check": [f"dropped: seen in {f:.0%} of frames (< {min_seen:.0%}, --min-seen)"
                      for _, f in dropped],
        })
        table = pd.concat([table, gone], ignore_index=True)
    if report.get("warnings"):
        table = pd.concat([table, pd.DataFrame({
            "marker": ALIGNMENT_ROW, "vertex": pd.array([None] * len(report["warnings"]),
                                                        dtype="Int64"),
            "role": "", "check": [f"warning: {w}" for w in report["warnings"]],
        })], ignore_index=True)
    return table[REPORT_COLUMNS]
