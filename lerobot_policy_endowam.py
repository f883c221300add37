"""Entry module found by LeRobot's plugin discovery (distribution name == module name).

Importing it registers the `endoscope` env config and the EndoWAM / lumen_servo policy configs
(`lerobot_endowam.plugin.register`).
"""

from lerobot_endowam import plugin

plugin.register()
