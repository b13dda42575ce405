import argparse

import pytest

from powersvc.argtypes import nonneg_float, pos_float


@pytest.mark.parametrize("fn,text", [(pos_float, "0"), (pos_float, "-1"), (pos_float, "nan"), (pos_float, "x"),
                                     (nonneg_float, "-0.5"), (nonneg_float, "inf"), (nonneg_float, "")])
def test_bad_values_are_rejected_with_a_message(fn, text):
    with pytest.raises(argparse.ArgumentTypeError):
        fn(text)


def test_good_values():
    assert pos_float("2.5") == 2.5 and nonneg_float("0") == 0.0
