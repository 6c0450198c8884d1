"""The line format of libsurvive text recordings: which ops are numeric tables, and their columns."""
from __future__ import annotations

# op -> (column names, number of numeric fields expected after the op)
NUMERIC_OPS = {
    "i": ("mask", "timecode", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz", "id"),
    "I": ("mask", "timecode", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz", "id"),
    "B": ("channel", "sensor", "timecode", "plane", "angle"),
    "W": ("channel", "sensor", "timecode", "half_clock"),
    "Y": ("channel", "timecode", "ootx", "gen"),
    "A": ("sensor", "acode", "timecode", "length", "angle", "lh"),
    "C": ("sensor", "timecode", "length"),
    "POSE": ("x", "y", "z", "qw", "qx", "qy", "qz"),
    "EXTERNAL_POSE": ("x", "y", "z", "qw", "qx", "qy", "qz"),
    "LH_POSE": ("x", "y", "z", "qw", "qx", "qy", "qz"),
    "IMU_SCALES": ("gyro_scale_mode", "acc_scale_mode"),
}


def special(dev: str, op: str) -> bool:
    """Lines that are not rows of a numeric table (configs, options, base-station poses)."""
    return op in ("CONFIG", "LH_POSE") or dev == "OPTION" or (op == "EXTERNAL_POSE" and dev.startswith("previous_LH"))


def table_key(dev: str, op: str) -> tuple[str, str]:
    """(device, op) of the table a numeric line goes to (reference poses `replay_<device>` -> the device)."""
    if op == "EXTERNAL_POSE" and dev.startswith("replay_"):
        return dev[len("replay_"):], op
    return dev, op
