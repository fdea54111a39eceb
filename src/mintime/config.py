"""The training configuration: one typed dataclass, its YAML file and its CLI flags.

`TrainConfig` extends the agent's hyper-parameters (`SACConfig`, Appendix A.1) with the task and
the run's schedule. Every field is a flag of `mintime train` (`--field-name`), generated from the
dataclass, and a key of `config.yaml`, which round-trips: `mintime train --config
runs/NAME/config.yaml --run-dir other` repeats a run. Precedence: defaults < `--config` file <
flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from mintime.agents.configs import SACConfig
from mintime.errors import UserError

# Fields that record what a run decided (not settings): in config.yaml, never flags.
RECORD_FIELDS = ("auto_time_limit",)

# Config fields that only apply to some formulations; the others ignore them.
#: The training loops of `--mode` (issue 7; ReLoD's local, remote-local and remote only).
MODES = ("sync", "async", "remote-local", "remote", "eval")

FORMULATION_FIELDS = {
    "min-time": ("time_limit", "reset_penalty"),
    "guiding": ("episode_length",),
    "contact": ("episode_length",),
}


@dataclass
class TrainConfig(SACConfig):
    """Everything that determines a training run (with the seed, its every number)."""

    env: str = "reacher-easy"
    formulation: str = "min-time"
    #: Steps per sub-episode, or "auto": run the initial-policy target-hit diagnostic first
    #: (Sec. 5) and use the time limit it recommends (`mintime hits`). None: the task's
    #: default (the paper's for a robot task, else 1000), written into config.yaml.
    time_limit: int | str | None = None
    reset_penalty: int = 20
    #: Guiding / contact episodes; None: the task's default (1000, a robot task's 150...).
    episode_length: int | None = None
    #: Env options (`--env-kwargs velocity_tolerance:None target_size:0.05`).
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    #: Budget in `step`: env steps plus the reset penalty charged at each timeout.
    steps: int = 100_000
    # Appendix A.1: warm-up 1000 env steps, batch 256, replay buffer 100K, one update every
    # 2 env steps.
    warmup: int = 1000
    batch_size: int = 256
    buffer_size: int = 100_000
    update_every: int = 2
    save_every: int = 10_000
    checkpoint_every: int = 10_000
    log_every: int = 1000
    #: Every this many steps, score the current policy on all three formulations of the task
    #: (`eval.csv`); 0: never.
    eval_every: int = 0
    eval_episodes: int = 10
    #: A goal-size curriculum (Sec. 6), `NAME:START-END@STEPS`, e.g. `target_size:0.05-0.015@200000`
    #: (see `mintime.curriculum`); None: none.
    curriculum: str | None = None
    #: Pixel tasks (PixelSAC, Appendix A.2): pixels cropped off every side of the rendered image
    #: (random crops in updates, the centre when acting).
    crop_pad: int = 4
    device: str = "auto"
    # The diagnostic behind --time-limit auto (fewer seeds than `mintime hits`' 30).
    hits_seeds: int = 5
    hits_steps: int = 20_000
    hits_time_limits: tuple[int, ...] = (1, 2, 5, 10, 25, 50, 100, 500, 1000, 5000)
    hits_threshold: float = 10.0
    #: Filled in by --time-limit auto: the diagnostic's recommendation (see hits/ in the run).
    auto_time_limit: dict[str, Any] | None = None
    #: torch intra-op threads; None keeps torch's default (the machine's cores).
    threads: int | None = None
    # Real-time learning (issue 7, docs/realtime.md).
    #: sync (learner between steps), async (learner in its own process), remote-local (act
    #: here, `mintime learner` elsewhere learns), remote (`mintime env-server` elsewhere runs
    #: the env; actor and learner here), eval (act with --policy, no learning).
    mode: str = "sync"
    #: remote-local: the learner's address; remote: the env server's (tcp://HOST:PORT).
    remote: str | None = None
    #: remote-local: while no learner is reachable, keep acting with the last policy
    #: (continue) or checkpoint and stop after 5 s (stop).
    on_learner_loss: str = "continue"
    #: Run each control cycle at a fixed period dt (seconds), with over-runs counted.
    realtime: bool = False
    dt: float = 0.04
    #: Real time: run the control thread under SCHED_FIFO where the system allows it (root,
    #: CAP_SYS_NICE or an rtprio limit), else as a normal process; the summary says which.
    realtime_priority: bool = True
    #: Env steps per control cycle, all with the cycle's action (one transition per cycle).
    action_repeat: int = 1
    #: Async mode: the learner's cap on updates per transition (0.5: one every 2 env steps).
    max_updates_per_step: float = 0.5
    #: Async mode: torch threads of the learner process; None: the machine's cores - 1 (>= 1).
    learner_threads: int | None = None
    #: Eval mode: the snapshot (snapshots/step_N.pt) to act with.
    policy: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.time_limit is None or self.episode_length is None:
            from mintime.envs.registry import formulation_defaults

            defaults = {**formulation_defaults(self.env, "min-time"),
                        **formulation_defaults(self.env, "guiding")}
            if self.time_limit is None:
                self.time_limit = defaults.get("time_limit", 1000)
            if self.episode_length is None:
                self.episode_length = defaults.get("episode_length", 1000)
        for name in ("steps", "batch_size", "buffer_size", "update_every", "save_every",
                     "checkpoint_every", "log_every"):
            if getattr(self, name) <= 0:
                raise UserError(f"{name} must be positive, got {getattr(self, name)}")
        if isinstance(self.time_limit, str) and self.time_limit != "auto":
            raise UserError(f"time_limit must be a positive integer or auto, got "
                            f"{self.time_limit!r}")
        if self.hits_seeds <= 0 or self.hits_steps <= 0:
            raise UserError("hits_seeds and hits_steps must be positive")
        if self.eval_every < 0:
            raise UserError(f"eval_every must be non-negative (0: no evaluation), got "
                            f"{self.eval_every}")
        if self.curriculum is not None:
            from mintime.curriculum import parse_curriculum

            parse_curriculum(self.curriculum)  # a UserError naming what is wrong
        if self.crop_pad < 0:
            raise UserError(f"crop_pad must be non-negative, got {self.crop_pad}")
        if self.eval_episodes <= 0:
            raise UserError(f"eval_episodes must be positive, got {self.eval_episodes}")
        if self.warmup < 0:
            raise UserError(f"warmup must be non-negative, got {self.warmup}")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise UserError(f"device must be cpu, cuda or auto, got {self.device!r}")
        if self.threads is not None and self.threads <= 0:
            raise UserError(f"threads must be positive, got {self.threads}")
        if self.mode not in MODES:
            raise UserError(f"unknown mode {self.mode!r}; use {', '.join(MODES)}")
        if self.mode in ("remote-local", "remote") and not self.remote:
            what = "the learner's" if self.mode == "remote-local" else "the env server's"
            raise UserError(f"--mode {self.mode} needs --remote tcp://HOST:PORT ({what} address)")
        if self.remote is not None and not str(self.remote).startswith(("tcp://", "ipc://")):
            raise UserError(f"--remote must be a tcp://HOST:PORT (or ipc://PATH) address, got "
                            f"{self.remote!r}")
        if self.on_learner_loss not in ("continue", "stop"):
            raise UserError(f"on_learner_loss must be continue or stop, got "
                            f"{self.on_learner_loss!r}")
        if self.mode == "eval" and not self.policy:
            raise UserError("--mode eval needs --policy PATH (a snapshots/step_N.pt file)")
        if not self.dt > 0:
            raise UserError(f"dt must be positive (seconds), got {self.dt}")
        if self.action_repeat < 1:
            raise UserError(f"action_repeat must be at least 1, got {self.action_repeat}")
        if not self.max_updates_per_step > 0:
            raise UserError(f"max_updates_per_step must be positive, got "
                            f"{self.max_updates_per_step}")
        if self.learner_threads is not None and self.learner_threads <= 0:
            raise UserError(f"learner_threads must be positive, got {self.learner_threads}")

    def env_options(self) -> dict[str, Any]:
        """The options `mintime.make` takes for this run's formulation and env."""
        own = FORMULATION_FIELDS.get(self.formulation, ())
        return {**{name: getattr(self, name) for name in own}, **self.env_kwargs}

    def sac_config(self) -> SACConfig:
        return SACConfig(**{f.name: getattr(self, f.name) for f in fields(SACConfig)})

    def pixel_sac_config(self) -> Any:
        """The PixelSACConfig of a pixel task: the SAC fields plus `crop_pad`."""
        from mintime.agents.configs import PixelSACConfig

        sac = {f.name: getattr(self, f.name) for f in fields(SACConfig)}
        return PixelSACConfig(**sac, crop_pad=self.crop_pad)

    # -- files -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        out["env_kwargs"] = {k: list(v) if isinstance(v, tuple) else v
                             for k, v in self.env_kwargs.items()}
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        if not isinstance(data, dict):
            raise UserError(f"{source}: expected a mapping of config fields")
        hints = typing.get_type_hints(cls)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise UserError(f"{source}: unknown config field(s) {', '.join(unknown)}")
        values = {name: _coerce(name, hints[name], value, source) for name, value in data.items()}
        return cls(**values)

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)


def load_config(path: str | Path) -> TrainConfig:
    from mintime.files import read_yaml

    return TrainConfig.from_dict(read_yaml(path, "config file") or {}, source=str(path))


def dump_config(config: TrainConfig) -> str:
    return yaml.safe_dump(config.to_dict(), sort_keys=False)


# -- values -------------------------------------------------------------------------------
def parse_value(text: str) -> Any:
    """A flag or `--env-kwargs` value: None/null, a number, a list (`0.5,1.2`), or a string."""
    if text.strip().lower() in ("none", "null", "~"):
        return None
    if "," in text:
        return [parse_value(part) for part in text.split(",")]
    for number in (int, float):  # YAML 1.1 reads "3e-4" as a string; Python does not
        try:
            return number(text)
        except ValueError:
            pass
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    return value if isinstance(value, int | float | bool | list) else text


def parse_env_kwargs(items: list[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise UserError(f"--env-kwargs expects key:value, got {item!r}")
        out[key] = parse_value(value)
    return out


def _coerce(name: str, hint: Any, value: Any, source: str) -> Any:
    """Check (and gently convert) one config value against its type hint."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        for option in options[:-1]:  # e.g. int | str: the first type that fits
            try:
                return _coerce(name, option, value, source)
            except UserError:
                pass
        return _coerce(name, options[-1], value, source)
    bad = UserError(f"{source}: {name} must be {_describe(hint)}, got {value!r}")
    if hint in (int, float) and isinstance(value, str):
        value = parse_value(value)  # YAML 1.1 leaves "3e-4" a string
    if hint is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
            raise bad
        return int(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise bad
        return value
    if origin is tuple:
        items = value if isinstance(value, list | tuple) else [value]
        item_hint = args[0]
        if args[-1] is not Ellipsis and len(items) != len(args):
            raise bad
        return tuple(_coerce(name, item_hint, v, source) for v in items)
    if origin is dict:
        if not isinstance(value, dict):
            raise bad
        return dict(value)
    raise TypeError(f"config field {name} has unsupported type {hint}")


def _describe(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        return f"a comma-separated list of {_describe(args[0])}s"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false",
            dict: "a mapping"}.get(hint, str(hint))


# -- flags --------------------------------------------------------------------------------
def add_config_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig field; unset flags stay out of the namespace (SUPPRESS)."""
    hints = typing.get_type_hints(TrainConfig)
    group = parser.add_argument_group("configuration (every field of config.yaml)")
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        if f.name in RECORD_FIELDS:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        help_text = f"default: {_show(default)}"
        if f.name == "env_kwargs":
            group.add_argument(flag, nargs="*", default=argparse.SUPPRESS, metavar="KEY:VALUE",
                               help="env options, e.g. velocity_tolerance:None")
        elif hints[f.name] is bool:
            group.add_argument(flag, action=argparse.BooleanOptionalAction,
                               default=argparse.SUPPRESS, help=help_text)
        else:
            group.add_argument(flag, dest=f.name, default=argparse.SUPPRESS, metavar="VALUE",
                               help=help_text)
    group.add_argument("--lr", default=argparse.SUPPRESS, metavar="VALUE",
                       help="sets --actor-lr, --critic-lr and --alpha-lr together")


def flag_values(args: argparse.Namespace) -> dict[str, Any]:
    """The config fields given as flags, parsed to values (not yet type-checked)."""
    names = {f.name for f in fields(TrainConfig)}
    given = {k: v for k, v in vars(args).items() if k in names}
    out: dict[str, Any] = {}
    for name, raw in given.items():
        if name == "env_kwargs":
            out[name] = parse_env_kwargs(raw)
        elif isinstance(raw, str):
            out[name] = parse_value(raw)
        else:
            out[name] = raw
    if "lr" in vars(args):
        lr = parse_value(args.lr)
        for name in ("actor_lr", "critic_lr", "alpha_lr"):
            out.setdefault(name, lr)
    # A flag's value is text: a string field takes it as written.
    for name in ("env", "formulation", "device", "mode", "policy", "remote", "on_learner_loss"):
        if name in given:
            out[name] = given[name]
    return out


def _show(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value)
