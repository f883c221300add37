"""`lumen_servo`: classical visual-servoing baseline that steers by the frame and reads the bending from the state (no learnable weights).

Only the config is imported here (cheap, registers `--policy.type=lumen_servo`); LeRobot imports
`modeling_lumen_servo` / `processor_lumen_servo` by naming convention when it builds the policy.
"""

from .configuration_lumen_servo import LumenServoConfig

__all__ = ["LumenServoConfig"]
