"""The counterexample store: real CartPole rollouts with the committed policy, run through pytester."""

import fnmatch
import hashlib
import json
import multiprocessing
import os
from pathlib import Path

import numpy as np
import pytest

from pytest_policysafety import find_counterexamples, safety_spec
from pytest_policysafety.known import KnownCounterexamples
from pytest_policysafety.store import CounterexampleStore, dumps, spec_file

HEAVY = {
    "masspole": (0.05, 0.25),
    "length": (0.4, 0.75),
    "force_mag": (7.0, 12.0),
    "state": [(-0.05, 0.05)] * 4,
}


def spec_source(limit=0.2, bounds=HEAVY, body="", name="test_heavy_pole", budget=15):
    return f"""
@safety_spec(env="CartPole-v1", bounds={bounds!r}, budget={budget}, shrink_budget=5)
def {name}(trajectory):
    {body}
    return {{"angle": {limit} - np.abs(trajectory.signal("theta")).max()}}
"""


def spec_module(*specs):
    return "import numpy as np\nfrom pytest_policysafety import safety_spec\n" + "\n".join(specs)


def key(params):
    return json.dumps(params, sort_keys=True)


def stored(path):
    return json.loads(path.read_text())["counterexamples"]


def record_of(report_path, name):
    return next(s for s in json.loads(report_path.read_text())["specs"] if s["nodeid"].endswith(name))


def test_spec_files_are_named_from_the_node_id_inside_the_store(tmp_path):
    ids = [
        "example_project/test_cartpole.py::test_pole",
        "test_cartpole.py::test_pole",
        "test_cartpole.py::TestPole::test_pole",
        "test_cartpole.py::test_pole[0.2]",
        "test_cartpole.py::test_pole[0_2_]",
        "../outside/test_x.py::test_pole",
    ]
    paths = [spec_file(tmp_path, nodeid) for nodeid in ids]
    assert paths[0] == tmp_path / "example_project" / "test_cartpole" / "test_pole.json"
    assert len(set(paths)) == len(ids)
    for path in paths:
        assert path.suffix == ".json" and path.resolve().is_relative_to(tmp_path.resolve())


def test_the_store_format_reads_back_equal_and_keeps_number_lists_on_one_line():
    document = {"b": [[-0.05, 0.05], [0.0, 1.0]], "a": {"state": [0.1, -0.2], "m": 0.1}, "c": None}
    text = dumps(document)
    assert json.loads(text) == document
    assert '"state": [0.1, -0.2]' in text and "[-0.05, 0.05]" in text
    assert text.index('"a"') < text.index('"b"') < text.index('"c"')


def test_under_xdist_every_failing_spec_is_stored_and_the_next_run_fails_it_as_known(
    pytester, cartpole_policy_path
):
    pytest.importorskip("xdist")
    pytester.makepyfile(
        test_specs=spec_module(
            spec_source(0.2, name="test_heavy_pole"),
            spec_source(0.15, name="test_tilt_015"),
            spec_source(0.1, name="test_tilt_010"),
            spec_source(0.5, name="test_lenient"),
        )
    )
    first = pytester.path / "first.json"
    result = pytester.runpytest_subprocess(
        f"--policy={cartpole_policy_path}", "-n", "2", f"--safety-report={first}", "-p", "no:cacheprovider"
    )
    result.assert_outcomes(passed=1, failed=3)
    store = pytester.path / ".policysafety" / "test_specs"
    assert sorted(p.name for p in store.iterdir()) == [
        "test_heavy_pole.json",
        "test_tilt_010.json",
        "test_tilt_015.json",
    ]
    digest = hashlib.sha256(cartpole_policy_path.read_bytes()).hexdigest()
    counts = {}
    for name in ("test_heavy_pole", "test_tilt_015", "test_tilt_010"):
        record = record_of(first, name)
        entries = stored(store / f"{name}.json")
        found = [c["params"] for c in record["counterexamples"]]
        found += [record["shrunk"]["params"], record["most_severe"]["params"]]
        assert len(entries) <= len(record["failure_modes"]) + 2  # one per mode, the shrunk, the most severe
        assert sorted(key(e["params"]) for e in entries) == sorted({key(p) for p in found})
        assert record["store"]["added"] == len(entries) and record["store"]["replayed"] == 0
        for entry in entries:
            assert entry["policy"] == {"file": "cartpole.zip", "sha256": digest}
            assert entry["episode_seed"] == 0 and entry["found_by"] == {"search": "bo", "seed": 0}
            assert entry["kind"] in ("mode", "shrunk", "most_severe") and entry["robustness"]["angle"] < 0
            assert entry["bounds"]["state"] == [[-0.05, 0.05]] * 4
        counts[name] = len(entries)
    assert record_of(first, "test_lenient")["store"]["added"] == 0

    second = pytester.path / "second.json"
    result = pytester.runpytest_subprocess(
        f"--policy={cartpole_policy_path}", "-n", "2", f"--safety-report={second}", "-p", "no:cacheprovider"
    )
    result.assert_outcomes(passed=1, failed=3)
    result.stdout.fnmatch_lines(
        ["*violated by a KNOWN counterexample from the store (.policysafety/test_specs/test_tilt_010.json)*"]
    )
    for name, count in counts.items():
        record = record_of(second, name)
        assert (
            record["evaluations"] == count == record["store"]["replayed"] == record["store"]["still_failing"]
        )
        assert record["store"]["added"] == 0
        # the same policy replays every stored counterexample bit for bit
        replayed = sorted((key(e["params"]), e["robustness"]["angle"]) for e in record["history"])
        entries = stored(store / f"{name}.json")
        assert replayed == sorted((key(e["params"]), e["robustness"]["angle"]) for e in entries)
    assert record_of(second, "test_lenient")["evaluations"] == 15


def test_entries_survive_editing_the_body_and_out_of_bounds_ones_are_reported_not_dropped(
    pytester, cartpole_policy_path
):
    def run(source, *args):
        pytester.makepyfile(test_specs=spec_module(source))
        report = pytester.path / "report.json"
        result = pytester.runpytest(
            f"--policy={cartpole_policy_path}", f"--safety-report={report}", "-p", "no:cacheprovider", *args
        )
        return result, record_of(report, "test_heavy_pole")

    result, record = run(spec_source())
    result.assert_outcomes(failed=1)
    path = pytester.path / ".policysafety" / "test_specs" / "test_heavy_pole.json"
    entries = stored(path)
    assert len(entries) == record["store"]["added"] >= 2

    # a new body, the same test: the stored counterexamples fail it before any search
    found = path.read_bytes()
    edited = 'theta = trajectory.signal("theta")  # the same criterion, written differently'
    result, record = run(spec_source(body=edited))
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(["*violated by a KNOWN counterexample from the store*no search was run"])
    assert record["evaluations"] == len(entries) and record["store"]["still_failing"] == len(entries)
    assert record["batch"] is None  # no search ran, so no batch chose these points
    assert path.read_bytes() == found  # a replay that adds nothing writes nothing, no timestamps

    # narrower bounds: the entries outside them are named in the failure, and stay in the file
    masses = sorted(e["params"]["masspole"] for e in entries)
    cut = (masses[0] + masses[-1]) / 2
    outside = sum(m > cut for m in masses)
    assert 0 < outside < len(entries)
    result, record = run(spec_source(bounds={**HEAVY, "masspole": (0.05, cut)}))
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        [
            "*KNOWN counterexample*",
            f"*{outside} stored counterexample(s) in .policysafety/test_specs/test_heavy_pole.json no longer fit*",
            "*masspole=* outside [[]0.05, *]",
        ]
    )
    assert record["store"]["out_of_bounds"] == outside
    assert record["store"]["replayed"] == len(entries) - outside
    assert len(stored(path)) == len(entries)

    # a body the policy now passes: every entry is replayed, passes, and is kept unchanged
    before = path.read_bytes()
    result, record = run(spec_source(limit=0.5), "-v")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(
        [
            f"*PASSED (no violation in 15 BO rollouts*; store: {len(entries)} replayed, {len(entries)} now pass)*"
        ]
    )
    assert record["store"]["now_passing"] == len(entries) and path.read_bytes() == before

    # a parameter dropped from the bounds: no entry fits; a warning says so, the file is kept
    bounds = {k: v for k, v in HEAVY.items() if k != "force_mag"}
    result, record = run(spec_source(limit=0.5, bounds=bounds))
    result.assert_outcomes(passed=1, warnings=1)
    result.stdout.fnmatch_lines(
        [
            "*StoreWarning: * stored counterexample(s) in * no longer fit*",
            "*unknown parameters [[]'force_mag'[]]*",
        ]
    )
    assert record["store"]["out_of_bounds"] == len(entries) and record["store"]["replayed"] == 0
    assert path.read_bytes() == before


def test_store_none_writes_nothing_and_the_ini_key_moves_the_store(pytester, cartpole_policy_path):
    pytester.makepyfile(test_specs=spec_module(spec_source()))
    result = pytester.runpytest(
        f"--policy={cartpole_policy_path}", "--safety-store=none", "-p", "no:cacheprovider"
    )
    result.assert_outcomes(failed=1)
    assert sorted(p.name for p in pytester.path.iterdir()) == ["test_specs.py"]

    pytester.makeini("[pytest]\nsafety_store = review/store\n")
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "-p", "no:cacheprovider")
    result.assert_outcomes(failed=1)
    assert stored(pytester.path / "review" / "store" / "test_specs" / "test_heavy_pole.json")
    assert not (pytester.path / ".policysafety").exists()


def test_a_broken_store_file_is_an_error_naming_it(pytester, cartpole_policy_path):
    pytester.makepyfile(test_specs=spec_module(spec_source()))
    path = pytester.path / ".policysafety" / "test_specs" / "test_heavy_pole.json"
    path.parent.mkdir(parents=True)
    path.write_text('<<<<<<< HEAD\n{"counterexamples": []}\n=======\n')
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "-p", "no:cacheprovider")
    result.assert_outcomes(errors=1)  # bad input: an error, not a finding
    result.stdout.fnmatch_lines(
        [
            "*safety spec 'test_heavy_pole': the counterexample store file *test_heavy_pole.json is not valid JSON*"
        ]
    )
    # a file that cannot be read at all: before, an OSError or UnicodeDecodeError traceback
    for unreadable, why in (
        (path.mkdir, "cannot be read (Is a directory)"),
        (lambda: path.symlink_to(path.name), "cannot be read (Too many levels of symbolic links)"),
        (
            lambda: path.write_bytes(b'{"counterexamples": ["\xff"]}'),
            "is not UTF-8 text ('utf-8' codec can't decode byte 0xff*)",
        ),
    ):
        path.rmdir() if path.is_dir() and not path.is_symlink() else path.unlink()
        unreadable()
        result = pytester.runpytest(f"--policy={cartpole_policy_path}", "-p", "no:cacheprovider")
        result.assert_outcomes(errors=1)
        result.stdout.fnmatch_lines(
            [
                "E   pytest_policysafety.SpecError: safety spec 'test_heavy_pole': the counterexample store "
                f"file .policysafety/test_specs/test_heavy_pole.json {why}; fix it or delete it"
            ]
        )
        assert "Traceback" not in result.stdout.str()


def test_a_store_file_that_goes_bad_before_the_findings_are_added_keeps_the_verdict(
    pytester, cartpole_policy_path
):
    # the file is read at the start (its replay) and again under the lock as the findings are
    # added: made a directory, or given bad JSON, in between (another process, a merge) it is a
    # write's error, a warning and the report's write_error, and the spec still fails on its own
    pytester.makepyfile(test_specs=spec_module(spec_source()))
    shown = ".policysafety/test_specs/test_heavy_pole.json"
    for bad, problem in (
        ("self.path.mkdir()", f"{shown}: [[]Errno 21[]] Is a directory: *"),
        (
            "self.path.write_text('<<<<<<< HEAD')",
            f"the counterexample store file {shown} is not valid JSON (*); fix it (an unresolved merge?) "
            "or delete it",
        ),
    ):
        pytester.makeconftest(
            f"""
import pytest_policysafety.store as store

real = store.CounterexampleStore.record


def record(self, known, result, spec):
    self.path.parent.mkdir(parents=True, exist_ok=True)
    {bad}
    return real(self, known, result, spec)


store.CounterexampleStore.record = record


def pytest_unconfigure(config):  # the run is in this process: leave the class as it was
    store.CounterexampleStore.record = real
"""
        )
        result = pytester.runpytest(
            f"--policy={cartpole_policy_path}", "-p", "no:cacheprovider", "--safety-report=r.json"
        )
        result.assert_outcomes(failed=1)  # the search's verdict, not an error in its place
        result.stdout.fnmatch_lines([f"*StoreWarning: could not write the counterexample store*{problem}"])
        record = record_of(pytester.path / "r.json", "test_heavy_pole")
        assert record["failing_evaluations"] > 0 and record["store"]["added"] == 0
        assert fnmatch.fnmatch(record["store"]["write_error"], problem)
        path = pytester.path / shown
        path.rmdir() if path.is_dir() else path.unlink()


@safety_spec(env="CartPole-v1", bounds=HEAVY, budget=3, shrink_budget=0)
def never_safe(trajectory):
    """Violated by every rollout: each search of 3 random rollouts stores up to 3 entries."""
    return -1.0 - float(np.abs(trajectory.signal("theta")).max())


def _record_many(store, nodeid, policy_path, first_seed, runs):
    from pytest_policysafety import load_policy

    spec, policy = never_safe.safety_spec, load_policy(policy_path)
    target = CounterexampleStore(store, nodeid, policy=str(policy_path))
    for episode_seed in range(first_seed, first_seed + runs):
        result = find_counterexamples(spec, policy, search="random", seed=0, episode_seed=episode_seed)
        target.record(KnownCounterexamples(target.path, str(target.path)), result, spec)


def test_concurrent_writers_lose_no_entry(tmp_path, cartpole_policy_path):
    context = multiprocessing.get_context("fork")
    workers = [
        context.Process(
            target=_record_many, args=(tmp_path, "t.py::never_safe", cartpole_policy_path, 100 * i, 8)
        )
        for i in range(3)
    ]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(120)
        assert worker.exitcode == 0
    entries = stored(spec_file(tmp_path, "t.py::never_safe"))
    assert sorted({e["episode_seed"] for e in entries}) == [100 * i + s for i in range(3) for s in range(8)]
    assert not list(tmp_path.rglob("*.tmp"))


def test_an_interrupted_write_leaves_the_previous_file_whole(
    tmp_path, cartpole_policy, cartpole_policy_path, monkeypatch
):
    spec = never_safe.safety_spec
    target = CounterexampleStore(tmp_path, "t.py::never_safe", policy=str(cartpole_policy_path))
    for episode_seed, interrupt in ((1, False), (2, True)):
        result = find_counterexamples(
            spec, cartpole_policy, search="random", seed=0, episode_seed=episode_seed
        )
        if interrupt:
            before = target.path.read_bytes()

            def interrupted(fd):
                raise KeyboardInterrupt

            monkeypatch.setattr(os, "fsync", interrupted)
            with pytest.raises(KeyboardInterrupt):
                target.record(KnownCounterexamples(target.path, ""), result, spec)
        else:
            target.record(KnownCounterexamples(target.path, ""), result, spec)
    assert target.path.read_bytes() == before
    assert {e["episode_seed"] for e in stored(target.path)} == {1}
    assert [p.name for p in Path(target.path.parent).iterdir()] == [target.path.name]


TWO_ENDS = """
import numpy as np
from pytest_policysafety import safety_spec

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15), "length": (0.4, 0.6)}, budget=40,
             shrink_budget=10, horizon=20)
def test_two_ends(trajectory):
    # a planted spec on real rollouts: too light or too heavy a pole fails, the middle passes
    m = trajectory.params["masspole"]
    return {"mass": min(m - 0.06, 0.14 - m) + 0.0 * float(trajectory.observations[-1, 0])}
"""


def test_the_replay_reports_as_many_known_modes_as_the_run_that_stored_them(pytester, cartpole_policy_path):
    pytester.makepyfile(test_two=TWO_ENDS)
    args = (f"--policy={cartpole_policy_path}", "-p", "no:cacheprovider", "--safety-workers=1")
    first = pytester.runpytest(*args, "--safety-report=first.json")
    first.assert_outcomes(failed=1)
    record = record_of(pytester.path / "first.json", "test_two_ends")
    modes = record["store"]["new_modes"]
    assert modes == len(record["failure_modes"]) == 2  # the two ends of the box
    for mode in record["failure_modes"]:  # each representative lies in the box its mode spans
        for name, value in mode["params"].items():
            assert mode["lower"][name] <= value <= mode["upper"][name]
    entries = stored(pytester.path / ".policysafety" / "test_two" / "test_two_ends.json")
    assert sorted({e["mode"] for e in entries}) == [0, 1]
    second = pytester.runpytest(*args, "--safety-report=second.json")
    second.assert_outcomes(failed=1)
    second.stdout.fnmatch_lines([f"*stored counterexamples still fail, in {modes} known failure modes*"])
    again = record_of(pytester.path / "second.json", "test_two_ends")
    assert again["store"]["known_modes"] == len(again["failure_modes"]) == modes


def test_ctrl_c_while_the_replays_result_is_built_keeps_each_replay_once(
    tmp_path, cartpole_policy, monkeypatch
):
    from pytest_policysafety import SearchInterrupted
    from pytest_policysafety.spec import SafetySpec

    spec = never_safe.safety_spec
    store = CounterexampleStore(
        tmp_path, "t.py::never_safe", policy={"fixture": "conftest.py::safety_policy"}
    )
    find_counterexamples(spec, cartpole_policy, search="random", seed=0, store=store)
    before = store.path.read_bytes()
    entries = len(stored(store.path))
    original, calls = SafetySpec.saddle_step, []

    def ctrl_c_once(self, trajectory, fixtures=None):  # Ctrl-C while the replays' saddle steps run
        if not calls:
            calls.append(trajectory)
            raise KeyboardInterrupt
        return original(self, trajectory, fixtures)

    monkeypatch.setattr(SafetySpec, "saddle_step", ctrl_c_once)
    with pytest.raises(SearchInterrupted) as info:
        find_counterexamples(spec, cartpole_policy, search="random", seed=0, store=store)
    result = info.value.result
    assert result.interrupted and result.phase == "store replay" and result.stored
    assert len(result.evaluations) == len(result.known.replayed) == entries  # each replay once
    assert len(result.failures) == entries and result.failure_modes
    assert store.path.read_bytes() == before  # the stored entries failed it: nothing to add
