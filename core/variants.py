"""Controllers by name, with their ablations: ``rlnn``, ``rlnn+frozen``, ``pid+shared``.

A variant is a controller kind and modifiers, each of which changes one mechanism, so
a comparison of two variants credits each mechanism with what it does:

=============  ======================================================================
modifier       what it changes
=============  ======================================================================
frozen         rlnn: no learning (the network as initialised, or as loaded)
zero           rlnn: every weight starts at zero (only the output biases can learn)
persistence    rlnn: the AAN's patient force is the last measured one, as ``pid``'s
               (the network still learns, unused)
assist         rlnn: the network's ``assist`` role (``core.rlnn.Role``): it learns an
               assistive force along the exercise; ``estimate``: the patient's force
               to come (the default)
continuous     rlnn, ``assist``: the continuous reinforcement (the default);
               ``binary``: the paper's, 1 for a failure, 0 for a success
governor       the governor on (``ControllerConfig.governor_n``); ``no-governor`` off
hold           the hold rule on (``ControllerConfig.hold_band_n``); ``no-hold`` off
shared         governor and hold on: the mechanisms ``rlnn`` has by default
=============  ======================================================================

``rlnn+persistence`` and ``pid+shared`` run the same sessions, measure for measure
(``tests/test_ablations.py``): the network acts only through its estimate. So do
``rlnn+assist+frozen`` and ``pid+shared``: the ``assist`` network starts with no force.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from amadeo_console.core.controllers import ControllerConfig, ControllerKind, Estimate
from amadeo_console.core.policy import is_policy, policy_action
from amadeo_console.core.rlnn import Reinforcement, Role

_RLNN_ONLY = ("frozen", "zero", "persistence", "assist", "estimate", "binary", "continuous")
MODIFIERS = (*_RLNN_ONLY, "governor", "no-governor", "hold", "no-hold", "shared")
"""Every modifier a variant may name (the module's table says what each does)."""


@dataclass(frozen=True)
class Variant:
    """A controller kind and its modifiers (``parse`` reads ``kind+modifier+...``)."""

    kind: ControllerKind = ControllerKind.RLNN
    modifiers: tuple[str, ...] = ()
    policy: str | None = None
    """A researcher's policy, ``python:module:factory`` (``core.policy``), over
    ``pid``'s force loop; None: the controller's own assistance."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", ControllerKind(self.kind))
        if self.policy is not None and (self.kind != ControllerKind.PID or self.modifiers):
            raise ValueError("a policy runs over the plain pid controller")
        for m in self.modifiers:
            if m not in MODIFIERS:
                raise ValueError(f"unknown modifier {m!r} (known: {', '.join(MODIFIERS)})")
            if m in _RLNN_ONLY and self.kind != ControllerKind.RLNN:
                raise ValueError(f"{m!r} is an rlnn modifier, not {self.kind}'s")
        for on, off in (("governor", "no-governor"), ("hold", "no-hold")):
            for named in (on, "shared"):
                if off in self.modifiers and named in self.modifiers:
                    raise ValueError(f"{named!r} and {off!r} contradict each other")
        for a, b in (("assist", "estimate"), ("binary", "continuous")):
            if a in self.modifiers and b in self.modifiers:
                raise ValueError(f"{a!r} and {b!r} contradict each other")
        signal = {"binary", "continuous"} & set(self.modifiers)
        if signal and "assist" not in self.modifiers:
            raise ValueError(f"{signal.pop()!r} is a reinforcement of rlnn+assist only")

    @classmethod
    def parse(cls, spec: str | ControllerKind | Variant) -> Variant:
        """``rlnn``, ``pid+shared``, ``rlnn+frozen+zero``...; a ValueError names what is
        wrong."""
        if isinstance(spec, Variant):
            return spec
        if is_policy(str(spec)):
            name = str(spec).strip()
            policy_action(name)  # a PolicyError (one line) if it does not load
            return cls(ControllerKind.PID, (), name)
        kind, *mods = str(spec).strip().lower().split("+")
        kinds = ", ".join(k.value for k in ControllerKind)
        try:
            controller = ControllerKind(kind)
        except ValueError:
            raise ValueError(f"unknown controller {kind!r} (known: {kinds})") from None
        return cls(controller, tuple(m.strip() for m in mods))

    @property
    def name(self) -> str:
        if self.policy is not None:
            return self.policy
        return "+".join((self.kind.value, *self.modifiers))

    def __str__(self) -> str:
        return self.name

    def apply(self, config: ControllerConfig) -> ControllerConfig:
        """``config`` as this variant: its kind, then each modifier."""
        config = replace(config, kind=self.kind)
        if self.policy is not None:
            return replace(config, action=policy_action(self.policy))
        mods = set(self.modifiers)
        if "frozen" in mods:
            config = replace(config, rlnn=replace(config.rlnn, learning=False))
        if "zero" in mods:
            config = replace(config, rlnn=replace(config.rlnn, init_range=0.0))
        if "persistence" in mods:
            config = replace(config, estimate=Estimate.PERSISTENCE)
        for field, choices in (("role", Role), ("reinforcement", Reinforcement)):
            for choice in choices:
                if choice.value in mods:
                    config = replace(config, rlnn=replace(config.rlnn, **{field: choice}))
        if mods & {"governor", "shared"}:
            config = replace(config, governor=True)
        if "no-governor" in mods:
            config = replace(config, governor=False)
        if mods & {"hold", "shared"}:
            config = replace(config, hold=True)
        if "no-hold" in mods:
            config = replace(config, hold=False)
        return config
