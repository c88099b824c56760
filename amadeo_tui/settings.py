"""The console's settings screen (``c``): the patient (a preset or a patient file) and
the RLNN's settings: hidden units, learning rate manual or self-adaptive within its
Max/Min, and the preset error.

Before start everything can be chosen (the session is built again with it); once a
session runs, the patient and the hidden units are fixed and shown greyed, and the
learning settings reach the controller from the next period.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

from rich.text import Text
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widget import Widget
from textual.widgets import Input, Label, Static

from amadeo_console.core.rlnn import RLNNConfig
from amadeo_console.emulator.patient import PRESETS, PatientFileError, load


@dataclass(frozen=True)
class Choice:
    """What the screen asks the runner for."""

    patient: str
    rlnn: RLNNConfig


NUMBERS = (
    # (field id, label, RLNNConfig attribute, parse)
    ("hidden", "hidden units", "hidden_units", int),
    ("rate", "rate (manual)", "learning_rate", float),
    ("rate-min", "rate Min", "learning_rate_min", float),
    ("rate-max", "rate Max", "learning_rate_max", float),
    ("preset", "preset error", "preset_error", float),
)


def parse_choice(patient: str, adaptive: bool, fields: dict[str, str], base: RLNNConfig) -> Choice:
    """The choice the fields say, checked; a ValueError names the first bad one."""
    patient = patient.strip()
    if not patient:
        raise ValueError("patient: give a preset or a .toml patient file")
    try:
        load(patient)
    except PatientFileError as exc:
        raise ValueError(str(exc)) from None
    values: dict[str, object] = {"adaptive_learning_rate": adaptive}
    for key, label, attr, kind in NUMBERS:
        text = fields[key].strip()
        try:
            values[attr] = kind(text)
        except ValueError:
            raise ValueError(
                f"{label}: {text!r} is not {'a whole' if kind is int else 'a'} number"
            ) from None
    try:
        rlnn = replace(base, **values)  # type: ignore[arg-type]
    except ValueError as exc:
        raise ValueError(str(exc)) from None
    return Choice(patient, rlnn)


class Field(Input):
    """A text field that leaves ``space`` to the app: the protective stop must work on
    this screen too (Textual gives a key an Input takes to the Input, before even a
    priority binding)."""

    def check_consume_key(self, key: str, character: str | None = None) -> bool:
        return key != "space" and super().check_consume_key(key, character)


class RateMode(Widget, can_focus=True):
    """Manual or self-adaptive learning rate: enter, left or right switches."""

    BINDINGS = [Binding("enter,left,right", "switch", "switch", show=False)]

    def __init__(self, adaptive: bool) -> None:
        super().__init__(id="adaptive")
        self.value = adaptive

    def render(self) -> Text:
        mark = ">" if self.has_focus else " "
        now = "self-adaptive (within Min-Max)" if self.value else "manual (the rate above)"
        return Text(f"{mark}rate mode      {now}   enter switches")

    def action_switch(self) -> None:
        self.value = not self.value
        self.refresh()

    def on_focus(self) -> None:
        self.refresh()

    def on_blur(self) -> None:
        self.refresh()


class SettingsScreen(ModalScreen[Choice | None]):
    """``apply`` takes the checked choice and raises ValueError (shown on the screen's
    error line) if the session refuses it; the screen closes when it is taken."""

    BINDINGS = [Binding("escape", "dismiss(None)", "cancel")]

    def __init__(
        self, patient: str, rlnn: RLNNConfig, rebuildable: bool, apply: Callable[[Choice], None]
    ) -> None:
        super().__init__()
        self.patient = patient
        self.rlnn = rlnn
        self.rebuildable = rebuildable
        self.apply = apply

    def compose(self) -> ComposeResult:
        fixed = not self.rebuildable
        with Vertical(id="settings"):
            yield Static("Session settings", id="settings-title")
            with Horizontal(classes="row"):
                yield Label("patient", classes="label")
                yield Field(self.patient, id="patient", disabled=fixed)
            yield Static(f"{'':16}{' '.join(PRESETS)} or a .toml", classes="hint")
            for key, label, attr, _ in NUMBERS:
                with Horizontal(classes="row"):
                    yield Label(label, classes="label")
                    value = getattr(self.rlnn, attr)
                    yield Field(f"{value:g}", id=key, disabled=fixed and key == "hidden")
            yield RateMode(self.rlnn.adaptive_learning_rate)
            note = "running: patient and hidden units are fixed" if fixed else "before start"
            yield Static(note, classes="hint")
            yield Static("", id="settings-error")
            yield Static("enter applies, escape cancels, tab next field", classes="hint")

    def on_input_submitted(self) -> None:
        self.submit()

    def submit(self) -> None:
        error = self.query_one("#settings-error", Static)
        fields = {key: self.query_one(f"#{key}", Input).value for key, *_ in NUMBERS}
        try:
            choice = parse_choice(
                self.query_one("#patient", Input).value,
                self.query_one("#adaptive", RateMode).value,
                fields,
                self.rlnn,
            )
            self.apply(choice)
        except ValueError as exc:
            error.update(f"not applied: {exc}")
            return
        self.dismiss(choice)
