"""Run-time simulator (ROS-free): model, front, loads, kernels and the Simulator."""

from .config import SimConfig, sim_config_from_dict
from .simulator import FrameStats, Simulator

__all__ = ["SimConfig", "sim_config_from_dict", "FrameStats", "Simulator"]
