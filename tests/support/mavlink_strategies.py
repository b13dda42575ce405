"""Hypothesis strategies of MAVLink messages for the validation tests: every message the decoder
reads, with any field values (non-finite, float32 extremes, integer sentinels, plausible ones)."""
from __future__ import annotations

import math

from hypothesis import strategies as st

from powersvc.adapters import mavlink_decode as md
from powersvc.adapters.mavlink_decode import mavlink

#: Values that break naive code (non-finite, float32 extremes, sentinels), among plausible ones (9 in
#: 10, so that whole messages pass the checks often enough to emit samples).
NASTY_FLOATS = st.one_of(
    [st.floats(-3.0, 3.0, width=32)] * 9
    + [st.sampled_from([math.inf, -math.inf, math.nan, 1e38, -1e38, 3.4e38, 1e-45, -0.0, 65535.0]),
       st.floats(width=32, allow_nan=True, allow_infinity=True)])
_INT_RANGES = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-2**15, 2**15 - 1),
               "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
               "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}


def _field_strategy(ftype: str, length: int):
    if ftype in ("float", "double"):
        one = NASTY_FLOATS
    elif ftype == "char":
        return st.just(b"")
    else:
        lo, hi = _INT_RANGES[ftype]
        one = st.one_of([st.integers(max(lo, 0), min(hi, 5000))] * 4
                        + [st.sampled_from([lo, hi, 0, 1, -1 if lo < 0 else hi - 1]), st.integers(lo, hi)])
    return st.lists(one, min_size=length, max_size=length) if length else one


#: Every message the decoder reads, as a Hypothesis strategy of encoded instances with any values.
_USED_CLASSES = [c for c in mavlink.mavlink_map.values() if c.id in md.USED_MSG_IDS]


def _message(cls):
    names = cls.fieldnames
    types = dict(zip(cls.fieldnames, cls.fieldtypes))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    return st.fixed_dictionaries({n: _field_strategy(types[n], lengths.get(n, 0)) for n in names}).map(
        lambda kw, cls=cls: cls(**kw))


ANY_USED_MESSAGE = st.one_of([_message(c) for c in _USED_CLASSES])
