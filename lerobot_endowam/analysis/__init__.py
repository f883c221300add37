"""Diagnostic probes of the project's own policies and labels, apart from the plugin's surface.

Each module runs as `python -m lerobot_endowam.analysis.<name>` or `endowam-analyze <name>`; their
committed results lie under `results/analysis/`. Nothing below `analysis/` (the dataset builder,
the policies, the env) imports it.
"""
