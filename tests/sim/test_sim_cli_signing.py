"""powersim --signing-key-file: signed outgoing traffic, unsigned commands rejected; bad key files exit 2."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

KEY = bytes(range(32))


def _powersim(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "sim.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def _ack(conn, timeout_s):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return m
    return None


def _arm(conn):
    conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)


def test_signed_vehicle_rejects_unsigned_commands(tmp_path):
    key_file = tmp_path / "key.hex"
    key_file.write_text(KEY.hex() + "\n")
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190, dialect="ardupilotmega")
    port = gcs.port.getsockname()[1]
    proc = _powersim(["--out", f"udpout:127.0.0.1:{port}", "--speedup", "1", "--duration", "20",
                      "--signing-key-file", str(key_file), "--no-noise"])
    try:
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert hb is not None
        assert hb.get_msgbuf()[2] & mavutil.mavlink.MAVLINK_IFLAG_SIGNED, "the vehicle signs what it sends"
        _arm(gcs)                                       # unsigned: must be ignored (no ACK)
        assert _ack(gcs, 1.5) is None
        gcs.setup_signing(KEY, sign_outgoing=True)
        _arm(gcs)                                       # signed with the right key: acknowledged
        ack = _ack(gcs, 3.0)
        assert ack is not None and ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        gcs.close()


@pytest.mark.parametrize("content", [b"short", b"zz" * 32])
def test_bad_signing_key_file_is_one_line_exit_2(tmp_path, content):
    key_file = tmp_path / "key"
    key_file.write_bytes(content)
    proc = _powersim(["--duration", "1", "--signing-key-file", str(key_file)])
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "signing key" in lines[0]
