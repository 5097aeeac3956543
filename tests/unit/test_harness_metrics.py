import json
import math

import pytest

from clients.harness.metrics import EpisodeRecord, EpisodeStore, format_table, summarise, summarise_suite


def rec(suite="hills", route=0, seed=0, success=True, coll=0, inv=0, dist=1000.0):
    return EpisodeRecord(
        suite=suite,
        route_index=route,
        seed=seed,
        agent="a",
        success=success,
        termination="success" if success else "collision",
        collisions=coll,
        lane_invasions=inv,
        distance_m=dist,
        steps=100,
    )


def test_suite_summary_means_and_stds_over_seeds():
    # seed 0: 2/2 success, 1 infraction over 2 km -> 0.5/km, mean distance 1000
    # seed 1: 1/2 success, 3 infractions over 1 km -> 3/km, mean distance 500
    records = [
        rec(seed=0, route=0, inv=1),
        rec(seed=0, route=1),
        rec(seed=1, route=0, coll=1, inv=2, success=False, dist=400.0),
        rec(seed=1, route=1, dist=600.0),
    ]
    s = summarise_suite(records)
    assert s.episodes == 4 and s.seeds == 2
    assert s.success_rate == pytest.approx(0.75)
    assert s.success_rate_std == pytest.approx(0.25)
    assert s.infractions_per_km == pytest.approx((0.5 + 3.0) / 2)
    assert s.infractions_per_km_std == pytest.approx(1.25)
    assert s.distance_m == pytest.approx(750.0)
    assert s.collisions == 1 and s.lane_invasions == 3


def test_zero_distance_does_not_hide_infractions():
    s = summarise_suite([rec(success=False, coll=1, dist=0.0)])
    assert math.isfinite(s.infractions_per_km) and s.infractions_per_km == pytest.approx(1000.0)


def test_mixed_suites_rejected_and_empty_rejected():
    with pytest.raises(ValueError):
        summarise_suite([rec(suite="hills"), rec(suite="busy_town")])
    with pytest.raises(ValueError):
        summarise_suite([])


def test_store_round_trip_and_resume(tmp_path):
    store = EpisodeStore(tmp_path)
    r = rec(route=3, seed=7)
    assert not store.has("hills", 3, 7)
    path = store.write(r)
    assert store.has("hills", 3, 7)
    assert json.loads(path.read_text())["route_index"] == 3
    assert EpisodeStore(tmp_path).load_all() == [r]
    assert not list(store.episodes_dir.glob(".*.tmp"))


def test_table_lists_every_suite():
    table = format_table("expert", summarise([rec(suite="hills"), rec(suite="roundabouts", success=False)]))
    assert "hills" in table and "roundabouts" in table
    assert "100.0" in table and "0.0" in table


def test_table_header_spells_infractions_per_km():
    header = format_table("expert", summarise([rec()])).splitlines()[0]
    assert "Infractions/km" in header and "Infra/km" not in header.replace("Infractions/km", "")


OLD_RECORD = {  # an episode file written before the diagnosis fields existed
    "suite": "busy_town",
    "route_index": 4,
    "seed": 1,
    "agent": "dgp",
    "success": False,
    "termination": "timeout",
    "collisions": 0,
    "lane_invasions": 2,
    "distance_m": 312.5,
    "steps": 1500,
    "deadline_misses": 3,
    "wall_time_s": 80.1,
    "latency_p50_ms": 31.0,
    "latency_p99_ms": 44.0,
}


def test_old_record_without_diagnosis_still_loads(tmp_path):
    r = EpisodeRecord.from_json(dict(OLD_RECORD))
    assert r.cause is None and r.failure_step is None and r.collision is None
    assert r.stuck_intervals == [] and r.fail_safe_streaks == [] and r.lane_invasions_detail == []
    assert r.service_fail_safes == 0 and r.route_progress is None
    # Even older: without the optional timing fields; unknown keys are ignored.
    core = {
        k: v for k, v in OLD_RECORD.items() if k not in ("deadline_misses", "wall_time_s", "latency_p50_ms")
    }
    assert EpisodeRecord.from_json({**core, "from_the_future": 1}).deadline_misses == 0
    with pytest.raises(ValueError, match="steps"):
        EpisodeRecord.from_json({k: v for k, v in OLD_RECORD.items() if k != "steps"})
    (tmp_path / "episodes").mkdir()
    (tmp_path / "episodes" / "busy_town__r04__s0001.json").write_text(json.dumps(OLD_RECORD))
    assert EpisodeStore(tmp_path).load_all() == [r]


def test_diagnosis_fields_round_trip(tmp_path):
    r = EpisodeRecord(
        **{
            **OLD_RECORD,
            "termination": "collision",
            "collisions": 1,
            "failure_step": 812,
            "cause": "collision_pedestrian",
            "collision": {"kind": "pedestrian", "index": 3, "x_m": 2.4, "y_m": -0.3, "side": "front"},
            "lane_invasions_detail": [
                {"step": 5, "kind": "off_road", "x_m": 1.0, "y_m": 2.0, "route_s_m": 3.0}
            ],
            "stuck_intervals": [{"start_step": 10, "steps": 120, "blocked": True, "blocker": "vehicle 2"}],
            "fail_safe_streaks": [{"start_step": 44, "steps": 3}],
            "service_fail_safes": 2,
            "route_progress": 0.5,
        }
    )
    EpisodeStore(tmp_path).write(r)
    assert EpisodeStore(tmp_path).load_all() == [r]


def test_a_corrupt_episode_file_is_set_aside_and_the_episode_counts_as_not_done(tmp_path, caplog):
    store = EpisodeStore(tmp_path)
    good = rec(route=0, seed=1)
    store.write(good)
    bad_path = store.path("hills", 1, 1)
    bad_path.write_text('{"suite": "hills", "route_ind')  # truncated
    (store.episodes_dir / "busy_town__r00__s0001.json").write_text("[1, 2]")  # valid JSON, not a record
    assert store.has("hills", 1, 1) is False
    assert store.load_all() == [good]
    assert not bad_path.exists() and (store.episodes_dir / (bad_path.name + ".corrupt")).exists()
    assert sorted(p.name for p in store.episodes_dir.glob("*.corrupt")) == [
        "busy_town__r00__s0001.json.corrupt",
        bad_path.name + ".corrupt",
    ]
    assert "not a readable episode record" in caplog.text
