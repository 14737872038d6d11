"""Swarm ground station: flatness-based explicit MPC for Crazyflie fleets."""

__version__ = "0.1.0"
