"""``compile(model) -> Skeleton``: a template model resolved to numbers and packed into index arrays.

Composition per segment s with parent p (proved on the cadop-pyCGM subject files and their static
trials, see docs/conventions.md and tests/test_realdata_model.py)::

    seg2world[s] = seg2world[p] · Pre[s] · J[s](q) · Post[s]

- ``Pre``: translation PRE-POSITION, rotation exp(PRE-ORIENTATION) (helical), i.e. a point x in the
  joint frame is ``pre_t + pre_R · x`` in the parent frame. Legacy and format-description files
  give the same thing as the segment's POSITION / ORIENTATION.
- ``J(q)``: the joint motion in the joint frame (``vststream.kinematics.tree``): Free is
  [rx ry rz tx ty tz] (rotation first, as the files' COVARIANCE and MEAN show), Ball a helical
  vector, HardySpicer exp(a0·q0)·exp(a1·q1), Hinge exp(a·q0).
- ``Post``: Nexus 1 POST-POSITION / POST-ORIENTATION taken as written (moved joint frame ->
  segment frame); Nexus 2 INVERSE-POST-* inverted: Post = (R_ipᵀ, -R_ipᵀ·t_ip). Every real file has
  zero post offsets, so this part follows the attribute names, not data.
- Markers: POSITION is in the segment frame (after Post).

A joint T entry that is a number locks that DOF at that value (``Skeleton.dof_locked``).
``compile(..., lock_prior_sd_rad=SD)`` (additive option, default off) reads the locked rotation
entries as a strong prior instead: the DOF is free, its MEAN is the lock value and its COVARIANCE
row and column become ``SD²`` on the diagonal (zero elsewhere), so the solver keeps it near the
lock unless the markers insist (``lock_prior_sd_mm`` does the same for locked translations of Free
joints; left locked when None). Measured on RoboSM / ANTO_M walking (docs/calibration.md): the
arms cannot follow a walking trial with the clavicle locks held hard, whatever the geometry.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from vststream.errors import TemplateError
from vststream.geometry.rotations import helical_to_matrix
from vststream.kinematics.build import SkeletonBuilder
from vststream.kinematics.tree import JointType, Skeleton

if TYPE_CHECKING:  # the template package imports kinematics.tree: avoid an import cycle at run time
    from vststream.template.model import TemplateModel, Vec

FloatArray = npt.NDArray[np.float64]


def post_transform(
    position: npt.ArrayLike, orientation: npt.ArrayLike, *, inverse: bool
) -> tuple[FloatArray, FloatArray]:
    """(post_R, post_t) from the file's post offset; ``inverse`` for the INVERSE-POST- form."""
    t = np.asarray(position, dtype=np.float64).reshape(3)
    r = helical_to_matrix(np.asarray(orientation, dtype=np.float64).reshape(3))
    if inverse:
        return r.T.copy(), -(r.T @ t)
    return r, t


def soften_locks(skel: Skeleton, sd_rad: float | None, sd_mm: float | None = None) -> Skeleton:
    """``skel`` with its locked DOFs turned into a prior on the lock value (see the module doc).

    sd_rad: prior SD of locked rotation entries (None: they stay locked); sd_mm: the same for
    locked translation entries (Free joints' last three). Returns ``skel`` itself when nothing
    changes."""
    for what, v in (("lock_prior_sd_rad", sd_rad), ("lock_prior_sd_mm", sd_mm)):
        if v is not None and not (np.isfinite(v) and v > 0.0):
            raise ValueError(f"{what} must be a finite number > 0 or None, got {v}")
    locked = skel.dof_locked.astype(bool)
    is_trans = np.zeros(skel.n_dof, dtype=bool)
    for s in range(skel.n_segments):
        if int(skel.joint_type[s]) == JointType.FREE:
            d0 = int(skel.dof_start[s])
            is_trans[d0 + 3 : d0 + 6] = True
    sd = np.full(skel.n_dof, np.nan)
    if sd_rad is not None:
        sd[~is_trans] = sd_rad
    if sd_mm is not None:
        sd[is_trans] = sd_mm
    soften = locked & np.isfinite(sd)
    if not soften.any():
        return skel
    cov = skel.covariance.copy()
    mean = skel.mean.copy()
    idx = np.flatnonzero(soften)
    cov[idx, :] = 0.0
    cov[:, idx] = 0.0
    cov[idx, idx] = sd[idx] ** 2
    mean[idx] = skel.dof_lock_value[idx]
    dof_locked = skel.dof_locked.copy()
    dof_locked[idx] = False
    lock_value = skel.dof_lock_value.copy()
    lock_value[idx] = 0.0  # the tree.Skeleton convention: 0 where free
    return dataclasses.replace(skel, covariance=cov, mean=mean, dof_locked=dof_locked, dof_lock_value=lock_value)


def compile(
    model: TemplateModel,
    overrides: Mapping[str, float] | None = None,
    *,
    name: str | None = None,
    lock_prior_sd_rad: float | None = None,
    lock_prior_sd_mm: float | None = None,
) -> Skeleton:
    """Resolve ``model`` with ``overrides`` (parameter name -> value) and build its Skeleton.

    lock_prior_sd_rad / lock_prior_sd_mm (default None: T numbers are hard locks): read the T
    locks as a prior of that SD on the lock value instead (``soften_locks``)."""
    if lock_prior_sd_rad is not None or lock_prior_sd_mm is not None:
        return soften_locks(compile(model, overrides, name=name), lock_prior_sd_rad, lock_prior_sd_mm)
    if not model.segments:
        raise TemplateError("the model has no segments: nothing to compile", path=model.path)
    values = model.parameter_values(overrides)

    def nums(vec: Vec, what: str, line: int | None) -> FloatArray:
        return np.array(model.resolve(vec, values, what=what, line=line), dtype=np.float64)

    b = SkeletonBuilder(name or model.name)
    try:
        for s in model.segments:
            j = s.joint
            pre_t = nums(j.pre_position, f"joint {j.name!r} PRE-POSITION", j.line)
            pre_o = nums(j.pre_orientation, f"joint {j.name!r} PRE-ORIENTATION", j.line)
            post_R, post_t = post_transform(
                nums(j.post_position, f"joint {j.name!r} POST-POSITION", j.line),
                nums(j.post_orientation, f"joint {j.name!r} POST-ORIENTATION", j.line),
                inverse=j.post_inverse,
            )
            axes = nums(j.axes, f"joint {j.name!r} AXIS", j.line)
            cov = nums(j.covariance, f"joint {j.name!r} COVARIANCE", j.line) if j.covariance else None
            b.add_segment(
                s.name,
                s.parent,
                j.type,
                joint_name=j.name,
                pre_position=pre_t,
                pre_orientation=pre_o,
                post_position=post_t,
                post_orientation=post_R,
                axis=axes if j.type == JointType.HINGE else None,
                axis_pair=axes if j.type == JointType.HARDYSPICER else None,
                mean=nums(j.mean, f"joint {j.name!r} MEAN", j.line),
                covariance=None if cov is None else cov.reshape(j.dof, j.dof),
                t=list(j.locks) if j.has_t else None,
            )
        for m in model.markers:
            pos = nums(m.position, f"marker {m.name!r} POSITION", m.line)
            mcov = nums(m.covariance, f"marker {m.name!r} COVARIANCE", m.line) if m.covariance else None
            b.add_marker(
                m.name,
                m.segment,
                pos,
                covariance=None if mcov is None else mcov.reshape(3, 3),
                weight=m.weight,
                status=m.status,
            )
        for st in model.sticks:
            b.add_stick(st.marker1, st.marker2)
        return b.build()
    except ValueError as exc:
        raise TemplateError(str(exc), path=model.path) from None
