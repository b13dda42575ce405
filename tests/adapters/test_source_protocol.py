"""The ``Source`` protocol (powersvc/adapters/source.py): the live link and every log reader
implement it; MISSION_CURRENT is decoded by the source (``mission_progress``), off a real UDP
socket and off a .tlog; a log's ``poll`` yields the samples its iteration yields."""
from __future__ import annotations

import io
import struct

import pytest

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.live import LiveSource
from powersvc.adapters.logs import DataFlashSource, TlogSource, ULogSource, open_log
from powersvc.adapters.mavlink_decode import mavutil
from powersvc.adapters.source import MissionDownloader, OutputLink, Source, SourceBase
from powersvc.core.limits import DropCounter
from powersvc.samples import MissionProgress
from support.logfiles import T0_US, tlog_bytes
from support.network import wait_for

UINT16_MAX = 0xFFFF


def _tlog_with_mission_current(tmp_path, totals: list[int]):
    """The helper's 10 Hz tlog, then one MISSION_CURRENT (seq k) per entry of ``totals``."""
    m = md.new_mavlink()
    m.srcSystem, m.srcComponent = 1, 1
    out = io.BytesIO(tlog_bytes(20))
    for k, total in enumerate(totals):
        out.write(struct.pack(">Q", T0_US + 3_000_000 + 100_000 * k) + m.mission_current_encode(k, total, 0, 0).pack(m))
    p = tmp_path / "mission.tlog"
    p.write_bytes(out.getvalue())
    return p


def test_every_source_type_satisfies_the_protocol(free_udp_port, tmp_path, dataflash_path, ulog_path):
    live = LiveSource(f"udpin:127.0.0.1:{free_udp_port}")
    logs = [open_log(_tlog_with_mission_current(tmp_path, [3])), open_log(dataflash_path), open_log(ulog_path)]
    try:
        assert [type(s) for s in logs] == [TlogSource, DataFlashSource, ULogSource]
        for src in [live, *logs]:
            assert isinstance(src, Source), type(src).__name__
            assert isinstance(src.drops, DropCounter) and isinstance(src.skipped_bytes, int)
        assert isinstance(live.link, OutputLink) and live.link.signing is None
        assert isinstance(live.missions, MissionDownloader) and live.length is None
        assert live.decoder is not None and live.expire() == [] and live.pending() is False
        for src in logs:  # a log has no link, no mission download, no admission of its own
            assert src.link is None and src.missions is None and src.expire() is None
            assert src.stale("1") is False and src.mission_progress("2") is None
        assert logs[0].length is None                              # a .tlog is framed, not counted
        assert logs[1].length == len(logs[1]) > 0 and logs[2].length == len(logs[2]) > 0
    finally:
        live.close()
        for src in logs:
            src.close()


def test_source_base_defaults_satisfy_the_protocol():
    class Scripted(SourceBase):
        def __init__(self) -> None:
            self.drops = DropCounter("scripted")

        def poll(self, timeout_s: float = 0.0):
            return []

    src = Scripted()
    assert isinstance(src, Source)
    assert (src.link, src.missions, src.decoder, src.length, src.expire()) == (None,) * 5
    assert src.mission_progress("1") is None and src.decode_drops("1") == {} and not src.stale("1")


def test_mission_progress_from_mission_current_on_a_udp_socket(free_udp_port):
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port}")
    tx = mavutil.mavlink_connection(f"udpout:127.0.0.1:{free_udp_port}", source_system=1, source_component=1,
                                    dialect="ardupilotmega")
    try:
        assert src.mission_progress("1") is None
        tx.mav.mission_current_send(2, 7, 0, 0)
        assert wait_for(lambda: (src.poll(0.02), src.mission_progress("1"))[1] is not None, 5.0)
        assert src.mission_progress("1") == MissionProgress(seq=2, total=7)
        tx.mav.mission_current_send(3, 0, 0, 0)          # 0: total not supported -> the last one holds
        assert wait_for(lambda: (src.poll(0.02), src.mission_progress("1"))[1].seq == 3, 5.0)
        assert src.mission_progress("1") == MissionProgress(seq=3, total=7)
        tx.mav.srcComponent = 191                         # not the autopilot: not its mission
        tx.mav.mission_current_send(0, 99, 0, 0)
        tx.mav.srcComponent = 1
        tx.mav.mission_current_send(4, UINT16_MAX, 0, 0)  # the mission was cleared
        assert wait_for(lambda: (src.poll(0.02), src.mission_progress("1"))[1].seq == 4, 5.0)
        assert src.mission_progress("1") == MissionProgress(seq=4, total=UINT16_MAX)
        assert src.mission_progress("2") is None and src.mission_progress("not-a-sysid") is None
        src.forget("1")
        assert src.mission_progress("1") is None
    finally:
        tx.close()
        src.close()


def test_mission_progress_from_mission_current_in_a_tlog(tmp_path):
    src = open_log(_tlog_with_mission_current(tmp_path, [5, 0, 4]))
    try:
        assert src.mission_progress("1") is None
        while src.pending():
            src.poll()
        assert src.mission_progress("1") == MissionProgress(seq=2, total=4)
    finally:
        src.close()


@pytest.mark.parametrize("which", ["tlog", "dataflash", "ulog"])
def test_log_poll_yields_the_iterations_samples(which, tmp_path, dataflash_path, ulog_path):
    path = {"tlog": lambda: _tlog_with_mission_current(tmp_path, [3]), "dataflash": lambda: dataflash_path,
            "ulog": lambda: ulog_path}[which]()
    a, b = open_log(path), open_log(path)
    try:
        polled = []
        while b.pending():
            batch = b.poll(0.0)
            assert batch
            polled += batch
        assert b.poll(0.0) == [] and not b.pending()
        assert [repr(s) for s in polled] == [repr(s) for s in a]   # (repr: NaN == NaN)
        assert b.duration_s == a.duration_s and b.drops.counts == a.drops.counts
    finally:
        a.close()
        b.close()
