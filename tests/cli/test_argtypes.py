import argparse

import pytest

from powersvc.argtypes import nonneg_float, port_number, pos_float, pos_int


@pytest.mark.parametrize("fn,text", [(pos_float, "0"), (pos_float, "-1"), (pos_float, "nan"), (pos_float, "x"),
                                     (nonneg_float, "-0.5"), (nonneg_float, "inf"), (nonneg_float, ""),
                                     (pos_int, "0"), (pos_int, "1.5"), (pos_int, "two"),
                                     (port_number, "-1"), (port_number, "65536"), (port_number, "http")])
def test_bad_values_are_rejected_with_a_message(fn, text):
    with pytest.raises(argparse.ArgumentTypeError):
        fn(text)


def test_good_values():
    assert pos_float("2.5") == 2.5 and nonneg_float("0") == 0.0 and pos_int("2") == 2
    assert port_number("0") == 0 and port_number("65535") == 65535


def test_demo_overlay_port_out_of_range_is_one_line_and_exit_2():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "powersvc", "demo", "--overlay-port", "70000"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and "65535" in err[0] and "Traceback" not in r.stderr, r.stderr
