"""Commands as sentences: "step 393: DoS forced on agent 3" (the status panel, replay).

One function turns an Applied record (testudo.model.messages) into the sentence a user reads; the
live dashboard and the replay both call it, so a command reads the same everywhere.
"""

from __future__ import annotations

from testudo.model.messages import (
    Applied,
    Enable,
    Pace,
    Pause,
    Resume,
    SetAttack,
    SetMode,
    Stall,
    StepOnce,
    StopAll,
    SwitchModel,
    TuneModel,
)

_MODES = {
    "force": "DoS forced on agent {a}",
    "auto": "agent {a} back to the scenario's attacks",
    "off": "attacks off for agent {a}",
}


def command_sentence(msg: Applied) -> str:
    """What the command did, with the step it took effect at."""
    cmd = msg.command
    if msg.error is not None or cmd is None:
        return f"step {msg.step}: refused `{msg.raw or '?'}`: {msg.error or 'unknown command'}"
    if isinstance(cmd, SetMode):
        what = _MODES[cmd.mode].format(a=cmd.agent)
    elif isinstance(cmd, SetAttack):
        parts = []
        if cmd.probability is not None:
            parts.append(f"attack probability set to {cmd.probability:g}")
        if cmd.max_burst is not None:
            parts.append(f"max burst set to {cmd.max_burst}")
        what = ", ".join(parts) or "attack parameters unchanged"
    elif isinstance(cmd, StopAll):
        what = "every attack stopped"
    elif isinstance(cmd, Enable):
        what = "attacks enabled again"
    elif isinstance(cmd, Pause):
        what = "clock paused"
    elif isinstance(cmd, Resume):
        what = "clock resumed"
    elif isinstance(cmd, StepOnce):
        what = "one step while paused"
    elif isinstance(cmd, SwitchModel):
        who = "all its receivers" if cmd.target is None else f"agent {cmd.target}"
        what = f"model {cmd.model} switched {'on' if cmd.on else 'off'} for {who}"
    elif isinstance(cmd, TuneModel):
        values = ", ".join(
            f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in cmd.values.items()
        )
        what = f"model {cmd.model} set to {values}"
    elif isinstance(cmd, Stall):
        what = f"agent {cmd.agent}'s process frozen for {cmd.ms:g} ms"
    elif isinstance(cmd, Pace):
        what = "pace set to as fast as lockstep" if cmd.hz == 0 else f"pace set to {cmd.hz:g} Hz"
    else:  # a new command type: say so rather than hide it
        what = type(cmd).__name__
    return f"step {msg.step}: {what}"
