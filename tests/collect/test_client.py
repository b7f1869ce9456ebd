"""The client's pace under push-back, against the loopback server."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

from perloc.collect.client import ClientConfig, Pacer, StreetViewClient
from perloc.sim.server import FaultConfig, StreetViewServer


def test_a_pause_begun_while_a_request_waits_holds_it():
    pacer = Pacer(max_rate=2.0)  # a request every 0.5 s
    pacer.wait()
    released = []
    waiter = threading.Thread(target=lambda: (pacer.wait(), released.append(time.monotonic())))
    waiter.start()  # its turn comes 0.5 s after the first
    time.sleep(0.1)
    paused_until = time.monotonic() + 1.0
    pacer.slow_down(pause=1.0)  # a push-back while it waits for its turn
    waiter.join()
    assert released[0] >= paused_until


def test_a_burst_of_push_backs_in_flight_is_one_pause(crawl_city):
    ids = list(crawl_city.nodes)[:40]
    faults = FaultConfig(pushback_rps=10, pushback_seconds=0.5)
    with StreetViewServer(crawl_city, faults=faults) as server, \
            StreetViewClient(ClientConfig.for_base(server.url, max_requests=16)) as client:
        with ThreadPoolExecutor(16) as pool:
            found = list(pool.map(client.metadata, ids))
    assert [r.pano.pano_id for r in found] == ids
    s = client.stats
    # the requests in flight when the server pushed back all got its page, but the client
    # paused and halved its pace once for them, not once per reply (before: as many pauses
    # as replies, each twice as long as the last)
    assert s.pushbacks > s.pauses >= 1, s
