"""Keep the course's processes at normal CPU priority, even after a video was encoded.

The AV1 encoder LeRobot records with (SVT-AV1) raises the thread that drives it to real-time
priority (``SCHED_FIFO`` 99) when it is allowed to, i.e. when the course runs as root, as in
containers and CI. A process started from that thread inherits the priority. A real-time
process that busy-waits, as LeRobot's Feetech driver does for every servo reply, then keeps a
CPU core from everything else, and on a small machine the simulated rig answering it misses the
driver's 50 ms deadline ("There is no status packet!"). So the course puts the thread back to
normal priority before it starts another process, and the rig does so for itself.
"""

from __future__ import annotations

import os


def normal_priority() -> None:
    """Put the calling thread back to the normal time-sharing policy, if it was raised.

    Lowering one's own priority is always allowed; on systems without these calls it does nothing.
    """
    if not hasattr(os, "sched_getscheduler") or os.sched_getscheduler(0) == os.SCHED_OTHER:
        return
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
