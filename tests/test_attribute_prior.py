"""The roof model's attribute prior: Bayes' rule on training counts of the roof-type code."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from cityweaver.generate import DEFAULT_ROOF_MODEL
from cityweaver.generate.attribute_prior import AttributePrior, attribute_value
from cityweaver.generate.roofs import RoofChoice
from cityweaver.geometry.roof_primitives import KINDS

COUNTS = {"roofType": {"1000": {"flat": 400}, "3100": {"gable": 190, "flat": 1, "hip": 9},
                       "2100": {"shed": 60, "flat": 2}, "rare": {"gable": 2}}}
RISE = {"gable": 0.35, "shed": 0.3}

probabilities = st.lists(st.floats(0.001, 1.0), min_size=len(KINDS), max_size=len(KINDS)).map(
    lambda v: np.array(v) / sum(v))


def test_the_shipped_model_reads_nrw_codes_as_the_training_data_do():
    """The shipped table: AdV 1000 is flat, 3100 gable, 2100 shed; both declare what they say."""
    cfg = json.loads((DEFAULT_ROOF_MODEL / "config.json").read_text())
    prior = RoofChoice.of(cfg).attributes
    assert prior is not None and "roofType" in prior.tables
    table = prior.tables["roofType"]
    assert table.values["1000"][KINDS.index("flat")] > 0.99
    assert table.values["3100"][KINDS.index("gable")] > 0.9
    assert table.values["2100"][KINDS.index("shed")] > 0.9
    head = np.full(len(KINDS), 1 / len(KINDS))
    assert prior.apply(head, {"roofType": 3100})[1] and not prior.apply(head, {"roofType": 1000})[1]
    assert set(prior.rise) == set(KINDS) - {"flat"}


@given(probabilities)
def test_no_known_code_leaves_the_head_alone(kind):
    prior = AttributePrior.from_counts(COUNTS, RISE)
    for attrs in ({}, {"roofType": "9999"}, {"roofType": "rare"}, {"function": "1000"}):
        out, declared = prior.apply(kind, attrs)
        assert np.allclose(out, kind) and not declared


@given(probabilities, st.sampled_from(["1000", "3100", "2100"]))
@settings(max_examples=50)
def test_a_code_moves_the_head_towards_what_it_says(kind, code):
    """The posterior is a distribution, and the code's own kind gains probability."""
    prior = AttributePrior.from_counts(COUNTS, RISE)
    out, declared = prior.apply(kind, {"roofType": code})
    assert np.isclose(out.sum(), 1.0) and (out >= 0).all()
    said = {"1000": "flat", "3100": "gable", "2100": "shed"}[code]
    assert out[KINDS.index(said)] >= kind[KINDS.index(said)] - 1e-12
    assert declared == (code != "1000")


def test_codes_are_one_key_whatever_their_type():
    assert attribute_value(3100) == attribute_value("3100") == attribute_value(3100.0) == "3100"
    assert attribute_value(" FLACHDACH ") == "FLACHDACH"


@given(probabilities, st.sampled_from(["1000", "3100", "2100", "9999"]))
@example(np.array([0.0625, 1, 1, 1, 1, 1]) / 5.0625, "1000")  # 6 decimals moved it by 2e-4
@settings(max_examples=30)
def test_the_config_round_trip_keeps_the_prior(kind, code):
    prior = AttributePrior.from_counts(COUNTS, RISE)
    again = AttributePrior.of(json.loads(json.dumps(prior.to_json())))
    assert again is not None and again.rise == prior.rise
    a, da = prior.apply(kind, {"roofType": code})
    b, db = again.apply(kind, {"roofType": code})
    assert da == db and np.allclose(a, b, atol=1e-5)  # stored to 6 significant digits


@pytest.mark.parametrize(("raw", "message"), [
    ("no", "choice.attributes is not an object"),
    ({"tables": {"roofType": {}}}, "choice.attributes.tables.roofType has no \"values\""),
    ({"tables": {"roofType": {"values": {"1000": {"dome": 1}}, "given": {"flat": 1}}}},
     "tables.roofType.values.1000 is not an object of kinds"),
    ({"tables": {"roofType": {"values": {"1000": {"flat": -1}}, "given": {"flat": 1}}}},
     "tables.roofType.values.1000 has no positive, finite probabilities"),
    ({"rise": {"flat": 0.3}}, "choice.attributes.rise: flat 0.3 is not a pitched kind"),
    ({"rise": {"gable": 2}}, "choice.attributes.rise: gable 2.0 is not a pitched kind"),
    ({"declared_below": 3}, "choice.attributes.declared_below 3.0 is not in [0, 1]"),
])
def test_a_bad_table_is_an_error_naming_its_entry(raw, message):
    with pytest.raises(ValueError, match="config.json: ") as info:
        RoofChoice.of({"choice": {"attributes": raw}})
    assert message in str(info.value)
