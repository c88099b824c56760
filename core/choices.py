"""The settings' choices a command line offers before it loads anything compiled: this
module imports nothing but the standard library, so ``amadeo --help`` and shell
completion stay fast. ``core.controllers`` and ``core.engine`` use them."""

from __future__ import annotations

from enum import StrEnum


class Estimate(StrEnum):
    """Where an rlnn controller's patient force comes from."""

    NETWORK = "network"
    PERSISTENCE = "persistence"


class Action(StrEnum):
    """What a researcher's policy (``core.policy``) commands, per finger."""

    FORCE = "force"
    """The assistive robot force the finger needs, N (times its sensitivity knob): the
    PID force loop, the setpoint and the safety stage follow, as for ``pid``."""
    OFFSET = "offset"
    """The setpoint's offset ahead of the finger's predicted position, mm (the servo
    pushes with its stiffness, 2 N/mm, times it): only the safety stage follows."""


class SafePolicy(StrEnum):
    """What a session does when its device reports SAFE (its watchdog latched)."""

    RESET = "reset"
    """Answer every SAFE STATE with RESET: assistance resumes by itself (batch runs)."""
    WAIT = "wait"
    """Hold (IDLE commands) until the operator calls ``Session.reset()`` (the console)."""


class WireProtocol(StrEnum):
    """What a standalone emulator speaks."""

    UDP = "udp"
    """Protocol v1 over UDP (``core.protocol``)."""
    TYROS = "tyros"
    """Tyromotion's tyroS data interface over TCP (``core.tyros``)."""
