"""Controllers for the tests (``--controller tests.controllers_support:NAME``).

``StandController`` never moves (registry tests).
"""

from __future__ import annotations

from dataclasses import dataclass

from traj_vln_mj.control.response import ResponseProfile


@dataclass(frozen=True, kw_only=True)
class StandConfig:
    """Settings of the test controller."""

    dt: float = 0.1
    label: str = "x"
    hold: bool = False


class StandController:
    """A Controller that never moves (for the registry tests)."""

    Config = StandConfig

    def __init__(self, config: StandConfig, *, profile: ResponseProfile | None = None) -> None:
        self.config, self.profile, self.dt = config, profile, config.dt

    def reset(self) -> None: ...

    def set_plan(self, plan: object) -> None: ...

    def request_turn(self, turn: object) -> None: ...

    def step(self, state: object) -> None:
        return None

    def sent(self, twist: object, dt: float) -> None: ...
