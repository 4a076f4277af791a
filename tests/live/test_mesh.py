"""Two hosts, one Zenoh network (issue 18 §1): bench.mesh on real network namespaces.

Host A (router_a, sim, fusion, controller, the harness) and host B (router_b,
both experts) are two network namespaces joined by a veth pair; router B
dials router A over mutual TLS with certificates made here. Checked:

- a lock-step landing through the mesh gives the row of the same trial
  flown on one router (outcome, touchdown, error, frames, selections);
- the added latency per router hop is measured (finite, and the round
  trips through two routers are real numbers > 0);
- the rules hold across the mesh: a near_expert on host B never reaches the
  controller's key on host A while its own key does; a client without a
  certificate is refused at router A's TLS port, router B's certificate is not.

Skipped, with the reason, only where network namespaces cannot be made
(not root, no iproute2, no netns support in the kernel or container).
"""
from __future__ import annotations

import math

import pytest

from bench import mesh


@pytest.fixture(scope="module")
def namespaces_work():
    try:
        with mesh.two_hosts(tag="probe"):
            pass
    except mesh.MeshUnavailable as e:
        pytest.skip(f"network namespaces cannot be made here: {e}")


def test_a_landing_through_the_mesh_is_the_landing_on_one_router(namespaces_work, tmp_path):
    # 13 m above the pad's roof (16.7 m in scene 3) and 3 m aside: a short landing, flown twice (mesh, one router)
    args = mesh.parse_args(["--pings", "30", "--start", "-78,73,30"])
    report = mesh.run(args, tmp_path)
    base, ours = report["baseline"], report["mesh"]
    summary = {k: (base[k], ours[k]) for k in mesh.COMPARED}
    assert ours["outcome"] == "touchdown" and ours["success"], summary
    assert report["same_row"], summary
    for size in ("small", "frame"):
        lat = report["latency"][size]
        assert lat["rtt_mesh_ms"]["p50"] > 0 and lat["rtt_one_router_ms"]["p50"] > 0, lat
        assert math.isfinite(lat["hop_ms_p50"]), lat
    assert report["rogue_seen"]["cmd"] == 0, report["rogue_seen"]
    assert report["rogue_seen"]["control"] > 0, "the control puts from host B never reached host A"
    assert report["rogue"] == {"no_cert_refused": True, "router_b_cert_accepted": True}, report["rogue"]
    print("\n" + mesh.summary_line(report))
