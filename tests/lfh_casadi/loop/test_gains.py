"""The loop's gains table: updates all or nothing, default gains for groups it does not know."""

from __future__ import annotations

import numpy as np
import pytest

from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.gains import GainsTable, UnknownGroups


def table() -> GainsTable:
    return GainsTable(("person", "tree"), [1.0, 0.5], [2.0, 1.5], "nominal", default=(3.0, 4.0))


def test_an_update_replaces_the_named_groups_only_and_bumps_the_version() -> None:
    t = table()
    t.update({"person": (4.0, 3.0)}, "fit:test")
    assert t.as_dict() == {"person": (4.0, 3.0), "tree": (0.5, 1.5)}
    assert t.source == "fit:test" and t.version == 1


def test_an_update_naming_an_unknown_group_is_rejected_whole() -> None:
    t = table()
    with pytest.raises(UnknownGroups) as err:
        t.update({"tree": (9.0, 9.0), "dragon": (1.0, 1.0), "cat": (1.0, 1.0)}, "message")
    assert err.value.unknown == ["cat", "dragon"] and err.value.known == ["person", "tree"]
    assert isinstance(err.value, ValidationError)
    assert t.as_dict() == {"person": (1.0, 2.0), "tree": (0.5, 1.5)}    # tree not half-applied
    assert t.source == "nominal" and t.version == 0


def test_groups_past_the_end_get_the_default_gains_and_rows_read_their_groups_gains() -> None:
    t = table()
    assert t.ensure(1) == [] and t.version == 0
    assert t.ensure(3) == ["group_2", "group_3"] and t.version == 1
    assert t.as_dict()["group_3"] == (3.0, 4.0) and len(t) == 4
    k1, k2 = t.row_gains(np.array([3, 0, 1, 0]))
    np.testing.assert_array_equal(k1, [3.0, 1.0, 0.5, 1.0])
    np.testing.assert_array_equal(k2, [4.0, 2.0, 1.5, 2.0])


def test_gains_of_the_wrong_length_are_refused() -> None:
    with pytest.raises(ValidationError, match="gains"):
        GainsTable(("a", "b"), [1.0], [1.0, 2.0])
