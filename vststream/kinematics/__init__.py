"""Compiled skeleton trees and forward kinematics."""

from __future__ import annotations

from vststream.kinematics.build import SkeletonBuilder
from vststream.kinematics.compile import compile
from vststream.kinematics.forward import Poses, forward
from vststream.kinematics.tree import JOINT_DOF, JointType, Skeleton

__all__ = ["JOINT_DOF", "JointType", "Poses", "Skeleton", "SkeletonBuilder", "compile", "forward"]
