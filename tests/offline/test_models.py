"""offline.models: every take (or the chosen ones) of a model through reduce / compress, and the refusals."""

from __future__ import annotations

import pytest
from test_dfly import build_model

from dragonfly_addon.core import DragonflyValidationError, encoding
from dragonfly_addon.core.offline import compress_model, reduce_model


def test_only_the_chosen_takes_change_and_the_input_stays_as_it_was():
    model = build_model(vertices=8, bones=4)
    first = model.takes[0].name
    assert len(model.takes) > 1
    before = list(model.takes)
    compressed, reports = compress_model(model, 0.001, relative=True, effort="fast", takes=[first])
    assert all(a is b for a, b in zip(model.takes, before, strict=True))  # a new model; the input is untouched
    assert [r.take for r in reports] == [first]
    assert compressed is not model and compressed.takes[0] is not model.takes[0]
    assert all(a is b for a, b in zip(compressed.takes[1:], model.takes[1:], strict=True))  # not chosen: the same
    reduced, reports = reduce_model(model, 0.001)
    assert [r.take for r in reports] == [t.name for t in model.takes]
    assert all(encoding(t) is None for t in reduced.takes)


@pytest.mark.parametrize("job", [reduce_model, compress_model])
def test_unknown_takes_and_bad_tolerances_are_refused_naming_them(job):
    model = build_model(vertices=8, bones=4)
    with pytest.raises(DragonflyValidationError, match=r"no take named 'nope' \(the model has "):
        job(model, 0.001, takes=["nope"])
    for tolerance in (-1.0, float("nan")):
        with pytest.raises(DragonflyValidationError, match="tolerance must be a number >= 0"):
            job(model, tolerance)
