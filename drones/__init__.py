"""Drone side: simulated drones and cflib radio workers."""
