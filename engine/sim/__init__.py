"""The simulator: procedural buildings with exact ground truth, a patrolling robot, noisy sensors.

Nothing else in ``engine`` imports this subpackage (a test enforces it); it needs ``embreex``.
"""

from engine.sim.noise import PRESETS, DepthNoise, DetectorNoise, NoiseConfig, noise_preset, oracle_detect
from engine.sim.render import RenderedView, Renderer
from engine.sim.robot import RobotConfig, TFNoise, patrol
from engine.sim.run import SimFrame, SimRun, TFEdge, make_run
from engine.sim.world import GroundTruthObject, World, generate_world

__all__ = [
    "PRESETS",
    "DepthNoise",
    "DetectorNoise",
    "GroundTruthObject",
    "NoiseConfig",
    "RenderedView",
    "Renderer",
    "RobotConfig",
    "SimFrame",
    "SimRun",
    "TFEdge",
    "TFNoise",
    "World",
    "generate_world",
    "make_run",
    "noise_preset",
    "oracle_detect",
    "patrol",
]
