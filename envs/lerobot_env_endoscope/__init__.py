"""MuJoCo flexible-endoscope navigation env (ureteroscopy, esophagoscopy, ERCP) for LeRobot."""

import gymnasium

# No max_episode_steps here: each procedure has its own limit (procedures.py, 300-360 steps) and
# the env ends its episodes there itself (truncated, outcome "timeout"); a registration-wide
# TimeLimit would cut the longer procedures short.
gymnasium.register(
    id="lerobot_env_endoscope/Endoscope-v0",
    entry_point="lerobot_env_endoscope.env:EndoscopeEnv",
)
# v1: the canonical viewpoint (the env's Version History).
gymnasium.register(
    id="lerobot_env_endoscope/Endoscope-v1",
    entry_point="lerobot_env_endoscope.env:EndoscopeEnv",
    kwargs={"viewpoint": "canonical"},
)
