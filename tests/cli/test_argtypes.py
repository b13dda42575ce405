import argparse

import pytest

from powersvc.argtypes import nonneg_float, pos_float, pos_int


@pytest.mark.parametrize("fn,text", [(pos_float, "0"), (pos_float, "-1"), (pos_float, "nan"), (pos_float, "x"),
                                     (nonneg_float, "-0.5"), (nonneg_float, "inf"), (nonneg_float, ""),
                                     (pos_int, "0"), (pos_int, "1.5"), (pos_int, "two")])
def test_bad_values_are_rejected_with_a_message(fn, text):
    with pytest.raises(argparse.ArgumentTypeError):
        fn(text)


def test_good_values():
    assert pos_float("2.5") == 2.5 and nonneg_float("0") == 0.0 and pos_int("2") == 2
