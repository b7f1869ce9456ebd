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
    # the server pushed back and the crawl still got every panorama; whether several
    # replies arrive in one burst depends on the moment (2026-12-25: 3 push-backs, each on
    # its own), so the burst itself is tested below with the replies' send times given
    assert s.pushbacks >= s.pauses >= 1, s


def test_push_backs_to_requests_sent_before_the_pause_are_that_pause():
    from perloc.collect.client import _PushBack

    client = StreetViewClient(ClientConfig.for_base("http://127.0.0.1:9"))
    sent = time.monotonic()
    for _ in range(5):  # five requests in flight, all pushed back
        client._pushed_back(_PushBack("429"), sent)
    s = client.stats
    # one pause and one cut of the pace for them, not one per reply (before: five pauses,
    # each twice as long as the last)
    assert (s.pushbacks, s.pauses) == (5, 1)
    assert client._pause == 1.0
    later = time.monotonic()  # a request sent after that pause began: a push-back of its own
    client._pushed_back(_PushBack("429"), later)
    assert (client.stats.pushbacks, client.stats.pauses) == (6, 2) and client._pause == 2.0
