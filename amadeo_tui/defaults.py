"""Texts and defaults the command line shows before it loads the engine: this module
imports nothing, so ``amadeo --help`` and shell completion stay fast."""

from __future__ import annotations

DEVICE_HELP = (
    "sim (in-process), emulator (bundled, over UDP on loopback), udp://HOST:PORT (protocol "
    "v1) or tyros://HOST[:PORT] (Tyromotion's tyroS data interface, 61585 by default)"
)
"""The device URLs a session takes (``amadeo_tui.sessions.device_for``)."""

DEFAULT_VARIANTS = (
    "rlnn", "rlnn+frozen", "rlnn+persistence", "rlnn+assist", "pid+shared", "pid", "emken",
    "wolbrecht", "constant",
)  # fmt: skip
"""The controllers ``amadeo compare`` runs unless told otherwise."""
