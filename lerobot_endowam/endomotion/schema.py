"""EndoMotion feature names: the one place the dataset builder and the policies agree on.

LeRobot's policy preprocessor keeps only batch keys starting with `observation.` or `action`,
so the supervision-only labels are float32 `observation.*` features; policies must keep them
out of their model inputs and normalisation (see `SUPERVISION_KEYS`).

Image coordinates of the OBBs: cx, cy, w, h as fractions of the image width/height with the
origin at the top-left pixel corner (x right, y down); angle in radians, counter-clockwise in the
image, in [-pi/2, pi/2). A target crop is the image inside that rotated box.

Episode-level metadata (procedure, source seed, roll augmentation) is stored as constant per-frame
columns under `endomotion.*`: LeRobot v3 has no custom per-episode columns that its writer and
merge tools carry, and keys outside `observation.`/`action` never reach a policy.
"""

from __future__ import annotations

IMAGE = "observation.images.endoscope"
STATE = "observation.state"
ACTION = "action"
ACTION_BINS = "observation.action_bins"  # per-axis bin index (float32 holding an int)
ACTION_VALID = "observation.action_valid"  # per-axis label validity (0/1)
TARGET_OBB = "observation.target_obb"  # Kalman-filtered OBB of the phase's task-relevant region
TARGET_VALID = "observation.target_valid"  # 1 where the region was detected in this frame (0: missed)
PHASE = "observation.phase"  # 0 entrance, 1 traversal, 2 localization

STATE_NAMES = ["insertion_mm", "roll_rad", "bending_rad"]
ACTION_NAMES = ["insertion", "roll", "bending"]
OBB_NAMES = ["cx", "cy", "w", "h", "angle_rad"]

SUPERVISION_KEYS = (ACTION_BINS, ACTION_VALID, TARGET_OBB, TARGET_VALID, PHASE)

PROCEDURE = "endomotion.procedure_index"  # index into lerobot_env_endoscope.procedures.PROCEDURES
SOURCE_SEED = "endomotion.source_seed"  # env seed of the expert rollout the episode comes from
ROLL_INDEX = "endomotion.roll_index"  # viewpoint augmentation index k (0 = the recorded view)
ROLL_DEG = "endomotion.roll_deg"  # camera roll this episode shows: k * 360 / rolls degrees
# Written by endowam-build-dataset in addition to `features()`; policies never need them.
EPISODE_FEATURES = {
    PROCEDURE: {"dtype": "int64", "shape": (1,), "names": ["procedure_index"]},
    SOURCE_SEED: {"dtype": "int64", "shape": (1,), "names": ["source_seed"]},
    ROLL_INDEX: {"dtype": "int64", "shape": (1,), "names": ["roll_index"]},
    ROLL_DEG: {"dtype": "float32", "shape": (1,), "names": ["roll_deg"]},
}


def features(image_size: int) -> dict:
    """LeRobotDataset.create(features=...) for EndoMotion."""
    return {
        IMAGE: {
            "dtype": "video",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        STATE: {"dtype": "float32", "shape": (3,), "names": STATE_NAMES},
        ACTION: {"dtype": "float32", "shape": (3,), "names": ACTION_NAMES},
        ACTION_BINS: {"dtype": "float32", "shape": (3,), "names": [f"{a}_bin" for a in ACTION_NAMES]},
        ACTION_VALID: {"dtype": "float32", "shape": (3,), "names": [f"{a}_valid" for a in ACTION_NAMES]},
        TARGET_OBB: {"dtype": "float32", "shape": (5,), "names": OBB_NAMES},
        TARGET_VALID: {"dtype": "float32", "shape": (1,), "names": ["target_valid"]},
        PHASE: {"dtype": "float32", "shape": (1,), "names": ["phase"]},
    }
