"""What a grasp-eval run measures: how many objects (a fixed, documented list), trials, seed."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# graspable by the PR2's 9 cm parallel gripper in every rest pose (the clamps, hammer and tools lie too
# flat or too wide for a top-down pinch; the crowd would not manage them either)
# (a mix first: boxy, round, elongated; ``--objects N`` takes the first N)
DEFAULT_OBJECTS = ("soap", "plastic_apple", "glue_1", "plastic_plum", "correction_fluid", "large_marker",
                   "plastic_orange", "blue_cup", "plastic_lemon", "plastic_peach", "repellent", "shampoo")


@dataclass(frozen=True)
class GraspEvalConfig:
    objects: int = 6
    trials: int = 8  # placements per object (N = 48 over the six); every method tries each
    seed: int = 0
    crowd_picks: int = 9  # the scripted participant's attempts per object, its rest poses in turn
    objects_dir: Path | None = None
    feedback: bool = True


def choose_objects(config: GraspEvalConfig, objects_dir: Path) -> list[Path]:
    """The first ``objects`` of DEFAULT_OBJECTS that the objects folder has (a fixed, documented set)."""
    available = [objects_dir / name for name in DEFAULT_OBJECTS if (objects_dir / name / "collision.obj").is_file()]
    if not available:
        raise FileNotFoundError(f"{objects_dir}: none of the evaluation's objects ({', '.join(DEFAULT_OBJECTS)})")
    if config.objects > len(available):
        raise ValueError(f"--objects {config.objects}: only {len(available)} of the evaluation's objects are in {objects_dir}")
    return available[:config.objects]
