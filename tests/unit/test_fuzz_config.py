"""Fuzzing the configuration boundary (Hypothesis, issue 15).

Over configurations built from the real schema (the keys of ``preset("air").to_dict()`` and of
:class:`grainfall.config.Config`, plus unknown keys) with random values of random types, the only
outcomes allowed are a valid :class:`Config` or a :class:`ConfigError` whose message names the
key; through ``grainfall run --set`` also a one-line error, a non-zero exit code and no run
directory left behind.
"""

from __future__ import annotations

import json
import math
import tempfile
import tomllib
import typing
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel
from typer.testing import CliRunner

import grainfall
from grainfall.config import Config, ConfigError, load_config

FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def _schema_keys(model: type[BaseModel], prefix: str = "") -> list[str]:
    """Every dotted key of the schema: sections and leaves, optional ones included."""
    keys = []
    for name, field in model.model_fields.items():
        key = prefix + name
        keys.append(key)
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            keys.extend(_schema_keys(ann, key + "."))
    return keys


def _data_keys(data: dict, prefix: str = "") -> list[str]:
    keys = []
    for k, v in data.items():
        keys.append(prefix + k)
        if isinstance(v, dict):
            keys.extend(_data_keys(v, prefix + k + "."))
    return keys


BASE = grainfall.preset("air")
SCHEMA_KEYS = sorted(set(_schema_keys(Config)) | set(_data_keys(BASE.to_dict())))
LEAF_KEYS = [k for k in SCHEMA_KEYS if not any(o.startswith(k + ".") for o in SCHEMA_KEYS)]
UNKNOWN_KEYS = ["nope", "cell.nope", "cell.width.x", "name.x", "fluid.forces.nope", "run.seed.x"]
WORDS = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=8)
KEYS = st.one_of(
    st.sampled_from(SCHEMA_KEYS),
    st.sampled_from(UNKNOWN_KEYS),
    st.lists(WORDS, min_size=1, max_size=3).map(".".join),
)
SCALARS = st.one_of(
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-2.0, max_value=2.0),  # near the allowed ranges
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 0.0, -0.0]),
    st.text(max_size=12),
    st.sampled_from(["gas", "liquid", "none", "cpu", "cuda", "normal", "uniform", "paper"]),
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=3)
        | st.dictionaries(st.one_of(WORDS, st.sampled_from(LEAF_KEYS)), inner, max_size=3)
    ),
    max_leaves=6,
)


def names_a_key(message: str, keys: typing.Iterable[str]) -> bool:
    """True if ``message`` names one of ``keys`` or a dotted prefix of one (the unknown part)."""
    for key in keys:
        parts = key.split(".")
        if any(".".join(parts[:n]) in message for n in range(len(parts), 0, -1)):
            return True
    return False


def check_outcome(make: typing.Callable[[], Config], keys: typing.Iterable[str]) -> Config | None:
    """Run ``make``: a valid Config, or a ConfigError naming one of ``keys``; nothing else."""
    keys = list(keys)
    try:
        cfg = make()
    except ConfigError as err:
        assert names_a_key(str(err), keys), (keys, str(err))
        event("ConfigError")
        return None
    event("valid Config")
    assert isinstance(cfg, Config)
    assert Config.model_validate(cfg.to_dict()) == cfg  # valid: it validates again, unchanged
    try:
        text = cfg.to_toml()
    except ConfigError:
        # the schema lets a non-finite stiffness through, TOML cannot hold it; the CLI refuses
        # it naming the key (test_bad_run_configuration_leaves_no_directory)
        assert any(not math.isfinite(v) for v in _floats(cfg.to_dict())), cfg
        return cfg
    assert Config.model_validate(tomllib.loads(text)) == cfg
    return cfg


def _floats(data: object) -> typing.Iterator[float]:
    """Every float in nested dicts and lists."""
    items = data.values() if isinstance(data, dict) else data if isinstance(data, list) else []
    for v in items:
        if isinstance(v, dict | list):
            yield from _floats(v)
        elif isinstance(v, float):
            yield v


def _canonical(data: object) -> object:
    """Nested data compared as values (dict order ignored, NaN equal to NaN)."""
    if isinstance(data, dict):
        return sorted((k, _canonical(v)) for k, v in data.items())
    if isinstance(data, list):
        return [_canonical(v) for v in data]
    if isinstance(data, float) and data != data:
        return "NaN"
    return (type(data).__name__, data)


@FUZZ
@given(st.sampled_from(["air", "water"]), st.dictionaries(KEYS, VALUES, min_size=1, max_size=3))
def test_with_overrides_of_random_values(name, overrides):
    if "name" not in overrides:  # preset(name, **overrides): `name` is its own argument
        check_outcome(lambda: grainfall.preset(name, **overrides), overrides)
    check_outcome(lambda: grainfall.preset(name).with_overrides(overrides), overrides)


def _field(key: str):
    """The pydantic field of a dotted leaf key of the schema."""
    model: type[BaseModel] = Config
    *sections, name = key.split(".")
    for sec in sections:
        model = model.model_fields[sec].annotation
    return model.model_fields[name]


def _near_default(key: str) -> st.SearchStrategy:
    """Values of the field's own type around its default: valid ones and the range edges."""
    field = _field(key)
    args = [a for a in typing.get_args(field.annotation) if a is not type(None)]
    kinds = args or [field.annotation]
    if typing.get_origin(field.annotation) is typing.Literal:
        return st.sampled_from(args) | st.text(max_size=6)
    default = field.default if isinstance(field.default, int | float) else 1.0
    if bool in kinds:
        return st.booleans()
    if int in kinds and float not in kinds:
        return st.integers(-2, 2 * int(default) + 2)
    if float in kinds:
        scale = abs(float(default)) or 1.0
        return st.floats(-0.1 * scale, 3.0 * scale) | st.sampled_from([0.0, scale, math.nan])
    return st.just(field.default)


NEAR = st.sampled_from([k for k in LEAF_KEYS if "." in k]).flatmap(
    lambda k: st.tuples(st.just(k), _near_default(k))
)


@settings(FUZZ, max_examples=200)
@given(st.lists(NEAR, min_size=1, max_size=4))
def test_with_overrides_near_the_defaults(pairs):
    overrides = dict(pairs)
    cfg = check_outcome(lambda: BASE.with_overrides(overrides), overrides)
    if cfg is not None:
        for key, v in overrides.items():  # what was set is what the Config holds
            got = cfg.to_dict()
            for part in key.split("."):
                got = got.get(part) if isinstance(got, dict) else None
            assert got == v or (got is None and v is None) or (v != v and got != got), key


def _literal(value: object) -> str:
    """A TOML-ish literal for ``--set key=value`` (also things TOML does not parse)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return {math.inf: "inf", -math.inf: "-inf"}.get(
            value, "nan" if value != value else repr(value)
        )
    if isinstance(value, str):
        return value
    return repr(value)


SET_VALUES = st.one_of(
    SCALARS.map(_literal),
    st.sampled_from(['"x"', "[1, 2]", "{a = 1}", "1e400", "-1e400", "0x10", "1_000", "", "="]),
)


@FUZZ
@given(st.lists(st.tuples(KEYS, SET_VALUES), min_size=1, max_size=3))
def test_with_overrides_of_key_value_strings(pairs):
    items = [f"{k}={v}" for k, v in pairs]
    check_outcome(lambda: BASE.with_overrides(items), [k for k, _ in pairs])


def _toml(data: dict) -> str:
    """TOML text of nested data (tables, arrays, inline tables, nan and inf floats)."""

    def string(v: str) -> str:  # a JSON string is a TOML basic string, but for DEL
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")

    def value(v: object) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if v != v else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        if isinstance(v, int):
            return str(v)
        if isinstance(v, str):
            return string(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{string(k)} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(type(v))

    lines: list[str] = []

    def table(d: dict, prefix: str) -> None:
        subs = {k: v for k, v in d.items() if isinstance(v, dict) and v}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in d.items():
            if k not in subs:
                lines.append(f"{string(k)} = {value(v)}")
        for k, v in subs.items():
            table(v, f"{prefix}.{string(k)}" if prefix else string(k))

    table(data, "")
    return "\n".join(lines) + "\n"


TOML_SCALARS = SCALARS.filter(lambda v: not (isinstance(v, int) and abs(v) >= 2**63))
TOML_VALUES = st.recursive(
    TOML_SCALARS,
    lambda inner: (
        st.lists(inner, max_size=3)
        | st.dictionaries(st.one_of(WORDS, st.sampled_from(LEAF_KEYS)), inner, max_size=3)
    ),
    max_leaves=6,
)


@st.composite
def config_documents(draw) -> dict:
    """A TOML document: the preset's data with random keys set (as nested tables)."""
    data = BASE.to_dict() if draw(st.booleans()) else {}
    if draw(st.integers(0, 4)) == 0:
        data["preset"] = draw(st.sampled_from(["air", "water", "mud"]) | TOML_SCALARS)
    for key, v in draw(st.dictionaries(KEYS, TOML_VALUES, min_size=1, max_size=3)).items():
        node = data
        *parents, last = key.split(".")
        for p in parents:
            if not isinstance(node.get(p), dict):
                node[p] = {}
            node = node[p]
        node[last] = v
    return data


@pytest.fixture(scope="module")
def toml_file(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz") / "config.toml"


@FUZZ
@given(config_documents())
def test_load_config_of_random_toml(toml_file, data):
    text = _toml(data)
    assert _canonical(tomllib.loads(text)) == _canonical(data)
    toml_file.write_text(text)
    check_outcome(lambda: load_config(toml_file), _data_keys(data))


@settings(FUZZ, max_examples=60)
@given(st.text(max_size=60))
def test_load_config_of_random_text(toml_file, text):
    toml_file.write_text(text, encoding="utf-8")
    try:
        keys = _data_keys(tomllib.loads(text))
    except tomllib.TOMLDecodeError:
        keys = [str(toml_file)]  # not TOML: the error names the file
    check_outcome(lambda: load_config(toml_file), keys)


# End to end through the CLI: `grainfall run --set key=value` with bad values -----------------
BAD_SETS = st.one_of(
    st.sampled_from(
        [
            ("friction.gamma_lambda", "-2"),
            ("cell.scale", "0"),
            ("cell.scale", "nan"),
            ("contacts.stiffness", "inf"),
            ("contacts.restitution", "1.5"),
            ("fluid.model", "honey"),
            ("grains.size_distribution", "[1, 2]"),
            ("run.seed", "-1"),
            ("time.until", "soon"),
            ("cell", "3"),
            ("name.first", "1"),
        ]
    ),
    st.tuples(st.sampled_from(UNKNOWN_KEYS), SET_VALUES),
    st.tuples(st.sampled_from(LEAF_KEYS), st.sampled_from(["{a = 1}", "[nan]", "-1e400", "nan"])),
)


@pytest.fixture(scope="module")
def run_root(tmp_path_factory):
    return tmp_path_factory.mktemp("cli-runs")


@settings(FUZZ, max_examples=12)
@given(bad=BAD_SETS)
def test_cli_run_with_a_bad_set(run_root, bad):
    from grainfall.cli import app

    key, value = bad
    out = Path(tempfile.mkdtemp(dir=run_root)) / "run"
    args = ["run", "--preset", "air", "--set", "cell.scale=0.05", "--set", 'fluid.model="none"']
    args += ["--set", f"{key}={value}", "--out", str(out), "--quiet"]  # the bad one last
    res = CliRunner().invoke(app, args, env={"GRAINFALL_DEBUG": ""})
    if res.exit_code == 0:  # e.g. "-1e400" read as a string by a string field: a valid run
        pytest.fail(f"bad value accepted: {key}={value}")
    assert res.exit_code == 2, (res.output, res.exception)
    assert isinstance(res.exception, SystemExit), res.exception
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert names_a_key(lines[0], [key]), lines[0]
    assert not out.exists()  # validated before the directory is created
