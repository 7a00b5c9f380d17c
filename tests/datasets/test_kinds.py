"""Dataset kinds: field declarations, the registry and sample validation."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from contactkit.datasets.kinds import DatasetKind, Field, get_kind, list_kinds, register_kind, validate_sample
from contactkit.errors import ContactkitError, SchemaError

KIND = DatasetKind(
    name="kind_under_test",
    version=1,
    fields=(
        Field("wrench", np.float32, (6,), units="N, N*m", frame="F"),
        Field("points", "f4", (None, 3), units="m", frame="W"),
        Field("t_ns", "int64", ()),
    ),
)


def good():
    return {
        "wrench": np.zeros(6, np.float32),
        "points": np.zeros((5, 3), np.float32),
        "t_ns": np.int64(3),
        "__key__": "ignored metadata",
    }


def test_valid_sample_passes_and_free_axis_accepts_any_length():
    validate_sample(KIND, good())
    s = good()
    s["points"] = np.zeros((0, 3), np.float32)
    validate_sample(KIND, s)


def test_dtype_is_normalised():
    assert KIND.field("wrench").dtype == "float32"
    assert KIND.field("points").dtype == "float32"
    assert KIND.fields_json()["points"]["shape"] == [None, 3]


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda s: s.pop("points"), "missing field 'points'"),
        (lambda s: s.update(extra=np.zeros(1)), "extra field 'extra'"),
        (lambda s: s.update(wrench=np.zeros(6, np.float64)), "field 'wrench' has dtype float64, expected float32"),
        (lambda s: s.update(wrench=np.zeros(7, np.float32)), "field 'wrench' has shape (7,), expected (6)"),
        (lambda s: s.update(points=np.zeros((4, 2), np.float32)), "field 'points' has shape (4, 2)"),
        (lambda s: s.update(t_ns=np.zeros(1, np.int64)), "field 't_ns' has shape (1,)"),
        (lambda s: s.update(t_ns=3), "field 't_ns' must be a numpy array"),
    ],
)
def test_schema_rejection_names_the_field(mutate, message):
    s = good()
    mutate(s)
    with pytest.raises(SchemaError) as err:
        validate_sample(KIND, s)
    assert message in str(err.value)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(name="a.b", dtype="float32", shape=()),
        dict(name="x", dtype="nonsense", shape=()),
        dict(name="x", dtype="float32", shape=(-1,)),
        dict(name="x", dtype="float32", shape=(4, 4, 3), encoding="png"),
        dict(name="x", dtype="uint8", shape=(4, 4, 3), encoding="bmp"),
        dict(name="x", dtype="object", shape=()),
    ],
)
def test_bad_field_declarations_raise(kwargs):
    with pytest.raises(SchemaError):
        Field(**kwargs)


def test_kind_rejects_duplicate_fields():
    with pytest.raises(SchemaError, match="duplicate"):
        DatasetKind("dup", 1, (Field("a", "f4", ()), Field("a", "f4", ())))


def test_registry_lookup_and_errors():
    assert "ft_pose" in list_kinds()
    assert get_kind("ft_pose").version == 1
    with pytest.raises(ContactkitError, match="known: .*ft_pose"):
        get_kind("no_such_kind")
    k = register_kind(DatasetKind("registry_test", 1, (Field("a", "float32", ()),)))
    assert get_kind("registry_test") is k
    register_kind(DatasetKind("registry_test", 1, (Field("a", "float32", ()),)))  # equal: no-op
    with pytest.raises(ContactkitError, match="already registered"):
        register_kind(DatasetKind("registry_test", 2, (Field("a", "float32", ()),)))
    register_kind(DatasetKind("registry_test", 2, (Field("a", "float32", ()),)), replace=True)
    assert get_kind("registry_test").version == 2


def test_registering_kinds_does_not_import_torch_or_zarr():
    code = (
        "import sys\n"
        "from contactkit.datasets.kinds import list_kinds, get_kind\n"
        "assert {'ft_pose', 'contact_dynamics'} <= set(list_kinds()); get_kind('ft_pose')\n"
        "bad = [m for m in ('torch', 'zarr', 'lightning', 'webdataset') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
