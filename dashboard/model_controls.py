"""The dashboard's controls of the fault models ([[attack.markov]], [[attack.budget]],
[[attack.delay]]), of the deception attacks ([[attack.inject]], [[attack.replay]]) and of the
real-time latency models ([[attack.latency]]), of the plug-in attackers ([[attack.plugin]]) and
of the explicit schedules ([[attack.schedule]], a switch alone):
per model a switch for all its receivers, and its numeric parameters (an injection's probability
and value[c], so "inject +0.5 on x[0] now" is one number; a latency's ms, max_ms or mean_ms, by
its distribution; a plug-in's numeric [attack.plugin.params]).

A switch publishes SwitchModel, a changed number TuneModel: the proxy checks it by the
scenario file's rules and records it (names.applied); an error comes back on the record and in
the applied-commands panel, and the control returns to the value in force. Commands from
elsewhere (`testudo attack --model`) are mirrored here without being sent back.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math

import viser

from testudo.dashboard.controls import Controls, Publish
from testudo.model.attack_config import (
    Deception,
    FaultModel,
    Inject,
    LatencyModel,
    MarkovLoss,
    Replay,
    retune,
    retune_deception,
    tunable,
)
from testudo.model.attack_schedule import schedule_name
from testudo.model.attacker import PluginAttack
from testudo.model.messages import Applied, SwitchModel, TuneModel
from testudo.model.scenario import Scenario


def model_label(name: str) -> str:
    """The label of a fault model's checkbox, "<name> on"."""
    return f"{name} on"


# The one number of each latency distribution (testudo.model.attack_config.LatencyModel).
LATENCY_KEY = {"fixed": "ms", "uniform": "max_ms", "exponential": "mean_ms", "lognormal": "mean_ms"}

Model = FaultModel | Deception | LatencyModel | PluginAttack


def _numbers(model: Model) -> dict[str, float]:
    """The model's numeric parameters as the controls show them (finite ones only)."""
    if isinstance(model, LatencyModel):
        key = LATENCY_KEY[model.distribution]
        return {key: float(getattr(model, key))}
    if isinstance(model, Inject):
        return {"probability": model.probability} | {
            f"value[{c}]": float(v) for c, v in enumerate(model.value)
        }
    if isinstance(model, Replay):
        return {}
    if isinstance(model, PluginAttack):
        return {k: float(v) for k, v in model.spec.params
                if isinstance(v, int | float) and not isinstance(v, bool)}  # fmt: skip
    keys = [k for k in tunable(model) if k not in ("mean_loss", "mean_burst", "strategy")]
    if isinstance(model, MarkovLoss):
        keys = ["p", "r", "loss_good", "loss_bad"]
    out = {}
    for k in keys:
        v = getattr(model, k)
        if isinstance(v, int | float) and math.isfinite(v):
            out[k] = float(v)
    return out


class ModelControls:
    """One folder per fault model: `<name> on` and a number per parameter."""

    def __init__(
        self, gui: viser.GuiApi, scenario: Scenario, controls: Controls, attack: Publish
    ) -> None:
        self._controls, self._attack = controls, attack
        self.models: dict[str, Model] = {
            m.name: m
            for m in (
                *scenario.attack.models,
                *scenario.attack.deceptions,
                *scenario.attack.latency,
                *scenario.attack.plugin,
            )
        }
        self.switch: dict[str, viser.GuiInputHandle] = {}
        self.params: dict[str, dict[str, viser.GuiInputHandle]] = {}
        for name, m in self.models.items():
            kind = (
                "Attack"
                if isinstance(m, Inject | Replay)
                else "Latency"
                if isinstance(m, LatencyModel)
                else "Attacker"
                if isinstance(m, PluginAttack)
                else "Fault model"
            )
            with gui.add_folder(f"{kind} {name}"):
                self.switch[name] = gui.add_checkbox(model_label(name), initial_value=True)
                self.params[name] = {
                    k: gui.add_number(k, initial_value=v, step=0.01 if v < 10 else 1.0)
                    for k, v in _numbers(m).items()
                }
            self.switch[name].on_update(lambda _e, n=name: self._on_switch(n))
            for k, h in self.params[name].items():
                h.on_update(lambda _e, n=name, k=k, h=h: self._on_number(n, k, float(h.value)))
        for i, sched in enumerate(scenario.attack.schedule):  # a switch each, no numbers
            name = schedule_name(i)
            with gui.add_folder(f"Schedule {name} ({sched.scope}, period {sched.period})"):
                self.switch[name] = gui.add_checkbox(model_label(name), initial_value=True)
            self.switch[name].on_update(lambda _e, n=name: self._on_switch(n))

    def _on_switch(self, name: str) -> None:
        if not self._controls._muted():
            self._attack(SwitchModel(name, bool(self.switch[name].value)))

    def _on_number(self, name: str, key: str, value: float) -> None:
        if not self._controls._muted():
            self._attack(TuneModel(name, {key: value}))

    def mirror(self, msg: Applied) -> None:
        """Show an applied model command (or undo a refused one) without sending it again."""
        cmd = msg.command
        with self._controls.quietly():
            if isinstance(cmd, SwitchModel) and cmd.model in self.switch and cmd.target is None:
                self.switch[cmd.model].value = cmd.on
            elif isinstance(cmd, TuneModel) and cmd.model in self.models:
                with contextlib.suppress(ValueError):  # the proxy applied it by these rules
                    m = self.models[cmd.model]
                    values = dict(cmd.values)
                    self.models[cmd.model] = (
                        _retuned_plugin(m, values)
                        if isinstance(m, PluginAttack)
                        else _retuned_latency(m, values)
                        if isinstance(m, LatencyModel)
                        else retune_deception(m, values)
                        if isinstance(m, Inject | Replay)
                        else retune(m, values)
                    )
                self._show(cmd.model)
            elif msg.error is not None:  # a refused change: back to the values in force
                for name in self.models:
                    self._show(name)

    def _show(self, name: str) -> None:
        for k, v in _numbers(self.models[name]).items():
            self.params[name][k].value = v


def _retuned_plugin(model: PluginAttack, values: dict[str, float | str]) -> PluginAttack:
    """A plug-in attacker with the params the proxy set live (it checked them)."""
    params = tuple((k, values.get(k, v)) for k, v in model.spec.params)
    return dataclasses.replace(model, spec=dataclasses.replace(model.spec, params=params))


def _retuned_latency(model: LatencyModel, values: dict[str, float | str]) -> LatencyModel:
    """A latency model with the values the wire applied (it checked them): only its
    distribution's number is shown, so only that one is taken."""
    key = LATENCY_KEY[model.distribution]
    value = values.get(key)
    if not isinstance(value, int | float):
        raise ValueError(f"{key}: no number for {model.name}")
    return dataclasses.replace(model, **{key: float(value)})
