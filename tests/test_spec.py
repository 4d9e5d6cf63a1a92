import math

import pytest

from fingerik_torch import INDEX, LITTLE, MIDDLE, PRESETS, RING, FingerSpec, get_spec


def test_table1_presets():
    assert INDEX.lengths == (0.050, 0.030, 0.025) and INDEX.coupling == 0.6175
    assert MIDDLE.lengths == (0.058, 0.035, 0.028) and MIDDLE.coupling == 0.4715
    assert RING.lengths == (0.055, 0.032, 0.025) and RING.coupling == 0.4390
    assert LITTLE.lengths == (0.045, 0.025, 0.022) and LITTLE.coupling == 0.4143


def test_lookup_by_name():
    for name, spec in PRESETS.items():
        assert get_spec(name) is spec
        assert get_spec(name.upper()) is spec
    assert get_spec(INDEX) is INDEX
    with pytest.raises(ValueError, match="unknown finger 'thumb'"):
        get_spec("thumb")


def test_spec_is_immutable():
    with pytest.raises(AttributeError):
        INDEX.coupling = 1.0  # type: ignore[misc]


def test_limits_are_normalised():
    spec = FingerSpec("f", (1, 2, 3), 0, limits=[[-1, 1], [0, 2]])
    assert spec.limits == ((-1.0, 1.0), (0.0, 2.0))
    assert spec.lengths == (1.0, 2.0, 3.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"lengths": (0.05, 0.0, 0.02)}, "l2 must be finite and > 0"),
        ({"lengths": (-0.05, 0.03, 0.02)}, "l1 must be finite and > 0"),
        ({"lengths": (0.05, 0.03, math.nan)}, "l3 must be finite and > 0"),
        ({"lengths": (0.05, math.inf, 0.02)}, "l2 must be finite and > 0"),
        ({"lengths": (0.05, 0.03)}, "must hold 3 values"),
        ({"coupling": -1.0}, "coupling"),
        ({"coupling": math.nan}, "coupling"),
        ({"coupling": math.inf}, "coupling"),
        ({"limits": ((0.0, 1.0), (1.0, 0.5))}, r"theta2 needs lower <= upper, got \(1.0, 0.5\)"),
        ({"limits": ((2.0, 1.0), (0.0, 1.0))}, "theta1 needs lower <= upper"),
        ({"limits": ((0.0, 1.0),)}, "2 .lo, hi. pairs"),
        ({"limits": "wide"}, "limits must be"),
    ],
)
def test_bad_spec_raises_naming_the_field(kwargs, message):
    fields = {"name": "bad", "lengths": (0.05, 0.03, 0.02), "coupling": 0.5} | kwargs
    with pytest.raises(ValueError, match=message):
        FingerSpec(**fields)
