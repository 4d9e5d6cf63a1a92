"""Hypothesis strategies: finger geometries nobody tuned the library on."""

from hypothesis import strategies as st

from fingerik_torch import FingerSpec

lengths_m = st.floats(min_value=0.005, max_value=0.080)
couplings = st.floats(min_value=0.0, max_value=1.5)


@st.composite
def finger_specs(draw) -> FingerSpec:
    return FingerSpec("random", (draw(lengths_m), draw(lengths_m), draw(lengths_m)), draw(couplings))


unit_floats = st.floats(min_value=0.0, max_value=1.0)
