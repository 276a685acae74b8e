"""Keep the course's processes at normal CPU priority, even after a video was encoded.

The AV1 encoder LeRobot records with (SVT-AV1) raises the thread that drives it to real-time
priority (``SCHED_FIFO`` 99) when it is allowed to, i.e. when the course runs as root, as in
containers and CI. A process started from that thread inherits the priority. A real-time
process that busy-waits, as LeRobot's Feetech driver does for every servo reply, then keeps a
CPU core from everything else, and on a small machine the simulated rig answering it misses the
driver's 50 ms deadline ("There is no status packet!"). So the course puts the thread back to
normal priority before it starts another process, and the rig and the policy server do so for
themselves.
"""

from __future__ import annotations

import os


def normal_priority() -> None:
    """Put every thread of this process back to the normal time-sharing policy, where one was raised.

    Not only the calling thread: a thread started while its parent ran real-time inherits the policy
    and keeps it (a test run that recorded a video was found with three such threads, idle until
    torch or a library gives them work; a real-time worker that computes or spins starves every
    normal process, such as a policy server that must handle Ctrl-C). Lowering a priority is always
    allowed; on systems without these calls (or without ``/proc``) it does what it can.
    """
    if not hasattr(os, "sched_getscheduler"):
        return
    for thread_id in _thread_ids():
        try:
            if os.sched_getscheduler(thread_id) != os.SCHED_OTHER:
                os.sched_setscheduler(thread_id, os.SCHED_OTHER, os.sched_param(0))
        except (ProcessLookupError, PermissionError):  # the thread ended meanwhile, or is not ours to change
            continue


def _thread_ids() -> list[int]:
    """This process's threads (Linux: ``/proc/self/task``); elsewhere only the calling one (``0``)."""
    try:
        return [int(name) for name in os.listdir("/proc/self/task")]
    except OSError:
        return [0]
