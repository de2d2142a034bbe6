"""Experiment files (TOML): a base configuration, a grid of parameter values, runs, seeds.

```toml
name = "ch4-p-mutation-layer2"     # default: the file name
description = "..."
runs = 5                           # runs per test
seed = 1                           # base seed; each run's seed derives from (seed, test, run)

[base]                             # the configuration every test starts from
world = "thesis"                   # a built-in world or floor plan, simulated with sim_seed ...
sim_seed = 1
# log = "path/to/log.clf"          # ... or a log file (truth.tum beside it is used when present)
method = "ga"
generations = 80                   # shorthand for ga.generations (any unambiguous field name)
fitness.layer = 2

[grid]                             # every combination is a test
"ga.p_mutation" = [0.01, 0.05, 0.1]

[zip]                              # varied together, value by value (equal lengths)
"fitness.w1" = [1.0, 0.5, 0.0]
"fitness.w2" = [0.0, 0.5, 1.0]
```

Keys name :class:`evoslam.config.RunConfig` settings with dots (``ga.population``);
a bare field name that belongs to exactly one section is accepted (``population``).
``--set KEY=VALUE`` overrides any key of the file (``runs=2``, ``base.generations=5``,
``grid.population=[10,20]``). Errors name the key.
"""

from __future__ import annotations

import itertools
import json
import tomllib
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ValidationError

from evoslam.config import OnlineConfig, RunConfig, deep_update, describe, read_toml
from evoslam.config.base import flatten
from evoslam.config.schema import current_name, first_name, moved_to
from evoslam.datasets import DATASETS
from evoslam.errors import ConfigError

# the sections of RunConfig (log, grid, fitness, ga, hom, ..., online, faults)
SECTIONS = tuple(
    k
    for k, f in RunConfig.model_fields.items()
    if isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel)
)
BASE_EXTRA = {"world": str, "log": str, "sim_seed": int, "truth": str, "truth_map": str}
TOP_KEYS = {"name", "description", "runs", "seed", "base", "grid", "zip"}


def _section_fields() -> dict[str, list[str]]:
    owners: dict[str, list[str]] = {}
    for sec in SECTIONS:
        model = type(getattr(RunConfig(), sec))
        for f, info in model.model_fields.items():
            if isinstance(info.annotation, type) and issubclass(info.annotation, BaseModel):
                continue  # a nested section (online.search) is named with its dots
            owners.setdefault(f, []).append(sec)
    return owners


def canonical_key(key: str, where: str) -> str:
    """``population`` → ``ga.population``; ``ga.population`` stays; unknown keys are errors.

    The data keys ``world`` and ``sim_seed`` may be varied too."""
    if key in ("world", "sim_seed"):
        return key
    key = current_name(key)  # a setting that moved (config.schema)
    parts = key.split(".")
    top = RunConfig.model_fields
    if len(parts) == 1:
        if key in top and key not in SECTIONS:
            return key
        flat = moved_to(f"online.{key}")  # an old flat [online] name (loop_every)
        if flat:
            return flat
        owners = _section_fields().get(key, [])
        if len(owners) == 1:
            return f"{owners[0]}.{key}"
        if len(owners) > 1:
            raise ConfigError(
                f"{where}: {key!r} is ambiguous: say " + " or ".join(f"{o}.{key}" for o in owners)
            )
        nested = [
            f"online.{s}.{key}"
            for s, f in OnlineConfig.model_fields.items()
            if key in f.annotation.model_fields  # type: ignore[union-attr]
        ]
        hint = (
            f" (a section's setting is named with its dots: {', '.join(nested)})" if nested else ""
        )
        raise ConfigError(f"{where}: unknown setting {key!r}{hint}")
    if parts[0] in SECTIONS:
        model: type[BaseModel] = type(getattr(RunConfig(), parts[0]))
        for part in parts[1:-1]:  # nested sections (online.search.epsilon)
            f = model.model_fields.get(part)
            if f is None or not (
                isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel)
            ):
                raise ConfigError(f"{where}: unknown setting {key!r}")
            model = f.annotation
        if parts[-1] in model.model_fields:
            return key
    raise ConfigError(f"{where}: unknown setting {key!r}")


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in flat.items():
        parts = k.split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return out


@dataclass
class Test:
    """One combination of parameter values."""

    index: int
    params: dict[str, Any]  # canonical key → value

    @property
    def label(self) -> str:
        return ", ".join(f"{k}={_fmt(v)}" for k, v in self.params.items()) or "base"

    @property
    def key(self) -> str:
        """The test as the store names it: canonical JSON of its parameters."""
        return json.dumps(self.params, sort_keys=True)

    @property
    def identity(self) -> int:
        """The number a new test's seeds derive from: its parameters under the names the
        settings were first released with (``ga.max_evaluations``), so it does not change
        when a setting moves. The store keeps each test's number with its runs, and a
        stored test's seeds come from there (:meth:`Experiment.run_seed`)."""
        first = {first_name(k): v for k, v in self.params.items()}
        return zlib.crc32(json.dumps(first, sort_keys=True).encode())


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


@dataclass
class Experiment:
    name: str
    description: str
    runs: int
    seed: int
    base: dict[str, Any]  # flat canonical keys, including world/log/sim_seed/truth
    grid: dict[str, list[Any]]
    zipped: dict[str, list[Any]]
    source: str = ""
    varied: list[str] = field(default_factory=list)

    def tests(self) -> list[Test]:
        keys = list(self.grid)
        combos = list(itertools.product(*self.grid.values())) if keys else [()]
        zkeys = list(self.zipped)
        zrows = list(zip(*self.zipped.values(), strict=True)) if zkeys else [()]
        out = []
        for combo in combos:
            for zrow in zrows:
                out.append(
                    Test(
                        len(out),
                        {
                            **dict(zip(keys, combo, strict=True)),
                            **dict(zip(zkeys, zrow, strict=True)),
                        },
                    )
                )
        return out

    def run_seed(self, test: Test, run: int, identity: int | None = None) -> int:
        """Seed of one run, from the base seed, the test's identity (the stored one, when
        given; else :attr:`Test.identity`) and the run number."""
        tid = test.identity if identity is None else identity
        return int(np.random.SeedSequence([self.seed, tid, run]).generate_state(1)[0])

    def config(self, test: Test, seed: int) -> RunConfig:
        """The RunConfig of one run (validated; errors name the experiment's keys)."""
        flat = {k: v for k, v in self.base.items() if k not in BASE_EXTRA}
        flat.update({k: v for k, v in test.params.items() if k not in BASE_EXTRA})
        flat["seed"] = seed
        try:
            return RunConfig.model_validate(_nest(flat))
        except ValidationError as exc:
            raise ConfigError(f"{self.source}: test {test.label!r}: {describe(exc)}") from None

    def data_source(self, test: Test) -> dict[str, Any]:
        """The data of a test's runs: a world and its simulation seed, or a log."""
        src = {**self.base, **test.params}
        return {k: src[k] for k in BASE_EXTRA if k in src}

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "runs": self.runs,
            "seed": self.seed,
            "base": self.base,
            "grid": self.grid,
            "zip": self.zipped,
        }


def parse_set(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` overrides (VALUE parsed as TOML, else kept as a string) into a nested dict."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        d = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = value
    return out


def load_experiment(path: str | Path, overrides: list[str] | None = None) -> Experiment:
    """Read and validate an experiment file; ``overrides`` are ``--set KEY=VALUE`` items."""
    p = Path(path)
    data = deep_update(read_toml(p), parse_set(overrides or []))
    src = str(p)
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise ConfigError(f"{src}: unknown key(s) {sorted(unknown)}; expected {sorted(TOP_KEYS)}")
    runs, seed = data.get("runs", 5), data.get("seed", 1)
    if not isinstance(runs, int) or isinstance(runs, bool) or runs < 1:
        raise ConfigError(f"{src}: runs must be a whole number ≥ 1, not {runs!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**63:
        raise ConfigError(f"{src}: seed must be a whole number ≥ 0, not {seed!r}")
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise ConfigError(f"{src}: {key} must be a string, not {data[key]!r}")
    base: dict[str, Any] = {}
    for k, v in flatten(data.get("base", {})).items():
        if k in BASE_EXTRA:
            if not isinstance(v, BASE_EXTRA[k]):
                raise ConfigError(f"{src}: base.{k} must be a {BASE_EXTRA[k].__name__}")
            base[k] = v
        else:
            base[canonical_key(k, f"{src}: base")] = v
    varies_world = "world" in flatten(data.get("grid", {})) or "world" in flatten(
        data.get("zip", {})
    )
    if ("world" in base or varies_world) == ("log" in base):
        raise ConfigError(f"{src}: base needs exactly one of world = NAME or log = FILE")
    if "log" in base and not Path(base["log"]).is_absolute():
        beside = (p.parent / base["log"]).resolve()  # relative to the experiment file ...
        if beside.exists() or base["log"] not in DATASETS:  # ... unless a standard log's name
            base["log"] = str(beside)
    grids = {}
    for section in ("grid", "zip"):
        g: dict[str, list[Any]] = {}
        for k, v in flatten(data.get(section, {})).items():
            ck = canonical_key(k, f"{src}: {section}")
            if not isinstance(v, list) or not v:
                raise ConfigError(f"{src}: {section}.{k} must be a non-empty list of values")
            g[ck] = v
        grids[section] = g
    lengths = {len(v) for v in grids["zip"].values()}
    if len(lengths) > 1:
        raise ConfigError(
            f"{src}: the lists in [zip] must have equal lengths, found {sorted(lengths)}"
        )
    both = set(grids["grid"]) & set(grids["zip"])
    if both:
        raise ConfigError(f"{src}: {sorted(both)} in both [grid] and [zip]")
    exp = Experiment(
        name=data.get("name", p.stem),
        description=data.get("description", ""),
        runs=runs,
        seed=seed,
        base=base,
        grid=grids["grid"],
        zipped=grids["zip"],
        source=src,
        varied=list(grids["grid"]) + list(grids["zip"]),
    )
    for t in exp.tests():  # validate every test's configuration before any work
        exp.config(t, 0)
    return exp
