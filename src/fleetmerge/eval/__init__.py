"""Rollouts, barriers and reports: how a fleet run is measured and shown."""
