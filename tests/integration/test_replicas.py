"""Two perception instances in one replica group over a real router: they share the vehicles,
and when one is killed the other serves its vehicles."""

from __future__ import annotations

import signal
import time
import urllib.request
from pathlib import Path

import pytest

from services.runtime import codec
from services.runtime.partition import owner
from services.runtime.topics import EMBEDDING, OBS
from tests.integration.conftest import free_port, publish_until, start_service, stop_process, tail
from tests.integration.messages import PERCEPTION_ENV, collect, observation

VEHICLES = [f"it-rep-{i}" for i in range(8)]


def _processed(port: int) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    for line in text.splitlines():
        if line.startswith("dgp_messages_processed_total") and 'source="stream"' in line:
            return float(line.split()[-1])
    return 0.0


@pytest.mark.slow
def test_replicas_share_the_vehicles_and_take_over_a_killed_ones(router_endpoint, zclient, tmp_path: Path):
    from clients.sim.env import SimEnv

    obs = SimEnv("town01", 0, 0).reset()
    names, ports, procs = ["it-rep-a", "it-rep-b"], [free_port(), free_port()], []
    for name, port in zip(names, ports, strict=True):
        env = {
            **PERCEPTION_ENV,  # untrained perception, no occupancy
            "DGP_PERCEPTION_REPLICA_GROUP": "it-group",
            "DGP_PERCEPTION_METRICS_PORT": str(port),
        }
        procs.append(start_service("perception", router_endpoint, tmp_path / f"{name}.log", name, env))
    subs = []
    try:
        queues = {}
        for v in VEHICLES:
            sub, q = collect(zclient, EMBEDDING.key(v), codec.decode_embedding)
            subs.append(sub)
            queues[v] = q
        # every vehicle is answered (by its owner)
        for v in VEHICLES:
            payload = observation(obs, v, 1).SerializeToString()
            publish_until(zclient, OBS.key(v), payload, queues[v], lambda m: m.header.sequence == 1)
        time.sleep(1.0)
        for q in queues.values():
            while not q.empty():
                q.get()
        # one sample each, once the subscriptions stand: exactly one embedding per vehicle (an
        # instance serving every vehicle would double them)
        for v in VEHICLES:
            zclient.put(OBS.key(v), observation(obs, v, 2).SerializeToString())
        time.sleep(3.0)
        answers = {v: [m.header.sequence for m in list(queues[v].queue)] for v in VEHICLES}
        assert all(a == [2] for a in answers.values()), answers
        # both instances did some of the work, as the rendezvous hash says
        expected = {n: [v for v in VEHICLES if owner(v, names) == n] for n in names}
        assert all(expected.values()), expected  # 8 vehicles: both own some (fixed names, fixed hash)
        assert all(_processed(p) > 0 for p in ports)

        # kill a: b takes over a's vehicles
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait(10)
        for v in expected["it-rep-a"]:
            payload = observation(obs, v, 3).SerializeToString()
            publish_until(zclient, OBS.key(v), payload, queues[v], lambda m: m.header.sequence == 3)
        assert procs[1].poll() is None, tail(tmp_path / "it-rep-b.log")
    finally:
        for sub in subs:
            sub.undeclare()
        for proc in procs:
            stop_process(proc)
