"""Label-set presets: what each of the paper's six letters means on a given task, with guidelines.

The letters are the same everywhere (I N G S C E, so classifiers and mappings share one alphabet); the
descriptions follow the oracle of each task (policy/envs/oracle.py, docs/envs.md "Oracle phases"): Push-T never
grasps (G and S do not occur), Lift never pushes (C and S do not occur). A preset only fills the label set's
names and descriptions and the guidelines: it can be applied to a project with votes, since its letters match.
"""

from __future__ import annotations

from typing import Any

from app.services.projects import DEFAULT_LABELS

PAPER_GUIDELINES = """\
Label each frame with the phase of the task it shows. Judge the **motion**, not only the still: play the
moments around the frame (Enter on the labelling page) when you are not sure.

- Choose **unsure** (U) when the frame could be either of two phases and the motion does not settle it.
- **Skip** (Space) only a frame you cannot judge at all (a broken image); someone else gets it.
"""

PUSHT_LABELS: list[dict[str, str]] = [
    {"letter": "I", "name": "Initial",
     "description": "The blue disk is far from the grey T (more than about one disk width away) and moves "
     "through free space towards it."},
    {"letter": "N", "name": "Near",
     "description": "The disk is close to the T (within about one disk width) but does not touch it: lining "
     "up for a push, or pausing a visible gap away between two pushes."},
    {"letter": "G", "name": "Grabbing",
     "description": "Does not occur on Push-T: nothing is grasped. A disk touching the T is C."},
    {"letter": "S", "name": "Stochastic",
     "description": "Does not occur on Push-T (no insertion or alignment with exploration)."},
    {"letter": "C", "name": "Continuous",
     "description": "The disk touches the T and pushes it: no gap between the disk and the T's outline. A "
     "short step back to re-place the disk between two pushes (under about a second) is still C."},
    {"letter": "E", "name": "End",
     "description": "The T covers the green target outline (the task is done); the disk may still move or "
     "back away."},
]

PUSHT_GUIDELINES = """\
## Push-T: push the grey T onto the green target with the blue disk

The disk only **pushes**: it never grasps, so **G** and **S** do not occur here.

- **I → N**: the disk comes within about one disk width of the T.
- **N → C**: the disk touches the T (no visible gap). Once pushing has started, a pause shorter than about a
  second while the disk walks around the T to push from another side is still **C**; a longer pause with a
  visible gap is **N**.
- **C → E**: the T lies on the target. Frames after that are **E** even if the disk keeps moving.

Contact is hard to see in a still: play the moments around the frame (Enter) and watch whether the T moves
with the disk.
"""

LIFT_LABELS: list[dict[str, str]] = [
    {"letter": "I", "name": "Initial",
     "description": "The gripper is far from the cube (more than about 10 cm, five cube widths) and moves "
     "through free space."},
    {"letter": "N", "name": "Near",
     "description": "The gripper is within about 10 cm of the cube, approaching or lowering onto it, with the "
     "cube not yet between its fingers."},
    {"letter": "G", "name": "Grabbing",
     "description": "The cube is between the open fingers (within about 2 cm of the grip point), the fingers "
     "close on it, or it is held and being lifted."},
    {"letter": "S", "name": "Stochastic",
     "description": "Does not occur on Lift (no insertion or alignment with exploration)."},
    {"letter": "C", "name": "Continuous",
     "description": "Does not occur on Lift: the cube is grasped, not pushed. Brushing the cube before the "
     "grasp is N."},
    {"letter": "E", "name": "End",
     "description": "The cube is lifted clear of the table (the task is done)."},
]

LIFT_GUIDELINES = """\
## Lift: grasp the cube and lift it

The gripper **grasps**: **C** and **S** do not occur here.

- **I → N**: the gripper comes within about 10 cm of the cube (about five cube widths).
- **N → G**: the cube is between the open fingers, even before they close: that is what a frame shows (the
  close command itself shows a step later).
- **G → E**: the cube is lifted clear of the table. Holding it up afterwards is **E**.

The camera image is small: play the moments around the frame (Enter) to see whether the fingers are closing.
"""


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"name": "paper", "title": "The paper's six categories (any task)", "labels": DEFAULT_LABELS,
              "guidelines": PAPER_GUIDELINES},
    "pusht": {"name": "pusht", "title": "Push-T (push the T onto the target; nothing is grasped)",
              "labels": PUSHT_LABELS, "guidelines": PUSHT_GUIDELINES + "\n" + PAPER_GUIDELINES},
    "lift": {"name": "lift", "title": "Lift (grasp the cube and lift it)", "labels": LIFT_LABELS,
             "guidelines": LIFT_GUIDELINES + "\n" + PAPER_GUIDELINES},
}


def list_presets() -> list[dict[str, Any]]:
    return list(PRESETS.values())


def preset_for_env(env: str | None) -> dict[str, Any] | None:
    """The preset of a recorded task ("pusht", "lift"; "can" labels like Lift), None for an unknown one."""
    name = {"can": "lift"}.get(env or "", env or "")
    return PRESETS.get(name) if name in ("pusht", "lift") else None
