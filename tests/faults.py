"""Faults the fleet tests inject through a run's ``update_hook``."""

from __future__ import annotations

from fleetmerge.fleet.robot import Update
from fleetmerge.fleet.rounds import UpdateHook


class Interrupt(Exception):
    """Stands for a killed process: raised inside a round, before the server merges."""


def crash_at(method: str, round_: int) -> UpdateHook:
    """An ``update_hook`` that raises :class:`Interrupt` in round ``round_`` of ``method``."""

    def hook(name: str, r: int, updates: list[Update]) -> list[Update]:
        if name == method and r == round_:
            raise Interrupt
        return updates

    return hook
