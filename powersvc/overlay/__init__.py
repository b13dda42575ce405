"""``powersvc overlay``: a live page for the ground station (docs/overlay.md).

* :mod:`powersvc.overlay.view` - records to a typed per-vehicle view model (pure);
* :mod:`powersvc.overlay.fleet` - the thread-safe store of every vehicle's latest records and history;
* :mod:`powersvc.overlay.feed` - Zenoh into the store (``powersvc/**``, liveliness, profiles);
* :mod:`powersvc.overlay.server` - the aiohttp server: the page, its assets, the WebSocket;
* ``static/`` - the page (HTML, CSS, JS) and the vendored uPlot (``static/vendor``, MIT, its LICENSE beside).
"""

__all__: list[str] = []
