"""The comma-separated integer lists of the command lines (--robots, --seeds): values, and one-line refusals."""

from __future__ import annotations

import argparse

import pytest

from services.cli import int_list, robot_counts


def test_lists_are_read_in_order():
    assert robot_counts("10,30,100") == [10, 30, 100]
    assert int_list("3,0,7,", "seeds", least=0) == [3, 0, 7]


@pytest.mark.parametrize(("text", "says"), [("10,x", "not a comma-separated list of robot counts"),
                                            ("0,5", "robot counts must be at least 1"),
                                            (",", "no robot counts")])
def test_bad_robot_counts_are_one_line(text, says):
    with pytest.raises(argparse.ArgumentTypeError, match=says):
        robot_counts(text)
