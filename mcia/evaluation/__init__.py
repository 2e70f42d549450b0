"""Evaluation (docs/METHOD.md §7): motion-quality metrics on joint positions, shared by every experiment."""

from mcia.evaluation.motion_metrics import (
    PENETRATION_THRESHOLD_M,
    bone_length_error,
    bone_lengths,
    foot_skating,
    foot_slides,
    jerk_curve,
    mean_jerk,
    partner_hip_distance,
    penetration_share,
)

__all__ = [
    "PENETRATION_THRESHOLD_M",
    "bone_length_error",
    "bone_lengths",
    "foot_skating",
    "foot_slides",
    "jerk_curve",
    "mean_jerk",
    "partner_hip_distance",
    "penetration_share",
]
