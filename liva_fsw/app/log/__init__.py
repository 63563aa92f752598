"""Flight logs and the live view: typed, compact MCAP logs and a Foxglove WebSocket server fed by
one recorder thread (foxglove-sdk).  See docs/operator.md.

* :mod:`.schemas` -- the log's own compact message types (fixed-layout CDR, ``ros2msg`` schemas);
* :mod:`.scene` -- Foxglove well-known messages: pool, markers, frames, paths, camera view;
* :mod:`.recorder` -- the loop's hand-off and the publisher thread, the MCAP and live sinks;
* :mod:`.reader` -- reading both log formats, recovery of cut-short logs.

The first log format (JSON on ``/liva/tick``) is :mod:`liva_fsw.app.flightlog`; it is still read.
"""
from liva_fsw.app.log.reader import Flight, is_complete, read_flight, recover, recover_dir, recover_in_place

__all__ = ["Flight", "is_complete", "read_flight", "recover", "recover_dir", "recover_in_place"]
