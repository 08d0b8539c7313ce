"""The zygote's entry point: ``python -m sim_bridge.backends.sumo --zygote FD libsumo|traci``
(started by SumoBackend, never by hand)."""

import sys

from sim_bridge.backends.sumo.worker import zygote_main

if len(sys.argv) == 4 and sys.argv[1] == "--zygote":
    zygote_main(int(sys.argv[2]), sys.argv[3] == "libsumo")
else:
    sys.exit("usage: python -m sim_bridge.backends.sumo --zygote FD libsumo|traci (started by SumoBackend)")
