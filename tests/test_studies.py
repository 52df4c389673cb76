"""Studies split into tasks: serial, two local processes and a Dask cluster give the same
numbers bit for bit (testudo/api/tasks.py, docs/studies.md), a killed worker's task is retried,
and bad executors, worker counts and addresses are one line each."""

from __future__ import annotations

import concurrent.futures as cf
import functools
import importlib
import os
import sys
from pathlib import Path

import cloudpickle
import numpy as np
import pytest
from distributed import Client, LocalCluster
from hypothesis import HealthCheck, given, settings
from strategies import GENERATED, Space, scenario_dicts, to_toml

import testudo
from testudo.agents import batched, robust_design
from testudo.agents import sweep as sweep_engine
from testudo.api import tasks
from testudo.frontend import cli
from testudo.frontend.bench.studies import blas_threads
from testudo.model.errors import ArgumentError, ScenarioError, StudyError
from testudo.model.scenario import parse_scenario
from testudo.network.session import free_port

api_simulate = importlib.import_module("testudo.api.simulate")  # testudo.api: simulate()

# The die-once wrapper below travels to Dask's workers by value: they cannot import tests/.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

TIMING = ("elapsed_s", "agent_steps_per_s")  # wall-clock figures: they differ run to run
SWEEP = {"alpha": [0.0, 0.5], "max_burst": [1, 3], "runs": 5, "modes": ("predict", "hold")}
GENERATED_SPACE = Space(max_followers=3, max_n=3, max_delay=2, steps=(8, 16))
DESIGN_SPACE = Space(max_followers=3, max_n=2, max_delay=1, steps=(8, 12), attacks=False)


@pytest.fixture(scope="module")
def pool():
    with tasks.LocalPool(2) as p:
        yield p


@pytest.fixture(scope="module")
def dask_executor():
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,  # fmt: skip
        Client(cluster) as client,
    ):
        yield client.get_executor()


def _figures(d: dict) -> dict:
    return {k: v for k, v in d.items() if k not in TIMING}


def _same_simulation(a, b) -> None:
    np.testing.assert_array_equal(a.ms, b.ms)
    np.testing.assert_array_equal(a.attack_share, b.attack_share)
    assert _figures(a.to_dict()) == _figures(b.to_dict())


def _same_sweep(a, b) -> None:
    for mode in a.noise_floor:
        np.testing.assert_array_equal(a.noise_floor[mode], b.noise_floor[mode])
        np.testing.assert_array_equal(a.diverged[mode], b.diverged[mode])
    np.testing.assert_array_equal(a.rows[1], b.rows[1])
    np.testing.assert_array_equal(a.cols[1], b.cols[1])
    assert a.to_dict() == b.to_dict()


def _same_design(a, b) -> None:
    np.testing.assert_array_equal(a.gains, b.gains)
    assert a.to_dict() == b.to_dict()


@pytest.fixture
def quick_design(monkeypatch):
    """The attack-aware search cut short (the same cut on every executor: the workers get
    restarts and maxiter as arguments of their tasks)."""
    fast = functools.partial(robust_design.design_attack_aware, restarts=0, maxiter=20)
    api_check = importlib.import_module("testudo.api.check")  # the module (testudo.api: check())
    monkeypatch.setattr(api_check, "design_attack_aware", fast)


@pytest.mark.process  # worker processes: in make test, not make check
def test_a_shipped_scenario_gives_the_same_numbers_on_every_executor(
    pool, dask_executor, quick_design
):
    sc = testudo.load_scenario("formation-wedge").with_overrides(steps=40)
    sims = [testudo.simulate(sc, runs=13, executor=ex) for ex in (None, pool, dask_executor)]
    fast = [testudo.simulate(sc, runs=9, fast_draws=True, executor=ex) for ex in (None, pool)]
    sweeps = [testudo.sweep(sc, **SWEEP, executor=ex) for ex in (None, pool, dask_executor)]
    paper = testudo.load_scenario("paper-example-1")
    designs = [testudo.design(paper, attacks=True, executor=ex)
               for ex in (None, pool, dask_executor)]  # fmt: skip
    for other in sims[1:]:
        _same_simulation(sims[0], other)
    _same_simulation(*fast)
    for other in sweeps[1:]:
        _same_sweep(sweeps[0], other)
    for other in designs[1:]:
        _same_design(designs[0], other)
    assert len(designs[0].figures["groups"]) > 1  # more than one task in the design


@pytest.mark.process  # worker processes: in make test, not make check
def test_the_reference_engine_and_the_exact_sweep_split_alike(pool):
    sc = testudo.load_scenario("formation-wedge").with_overrides(steps=30)
    ref = [testudo.simulate(sc, runs=3, engine="reference", executor=ex) for ex in (None, pool)]
    _same_simulation(*ref)
    grid = {"mean_loss": [0.1, 0.6], "mean_burst": [1.0, 2.0], "runs": 4, "modes": ("predict",)}
    markov = [testudo.sweep(sc, **grid, executor=ex) for ex in (None, pool)]
    _same_sweep(*markov)
    assert markov[0].figures["infeasible"] == [[1, 0]]  # 0.6 with bursts of 1: no chain


@settings(max_examples=3, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(scenario_dicts(GENERATED_SPACE))
@pytest.mark.process  # worker processes: in make test, not make check
def test_a_generated_scenario_gives_the_same_numbers_on_every_executor(pool, dask_executor, d):
    sc = parse_scenario(to_toml(d), GENERATED)
    grid = {**SWEEP, "runs": 3}
    serial_sim, serial_sweep = testudo.simulate(sc, runs=5), testudo.sweep(sc, **grid)
    for ex in (pool, dask_executor):
        _same_simulation(serial_sim, testudo.simulate(sc, runs=5, executor=ex))
        _same_sweep(serial_sweep, testudo.sweep(sc, **grid, executor=ex))


@settings(max_examples=2, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(scenario_dicts(DESIGN_SPACE))
@pytest.mark.process  # worker processes: in make test, not make check
def test_a_generated_design_gives_the_same_gains_on_every_executor(
    pool, dask_executor, quick_design, d
):
    # design --attacks needs "predict" and a receiver-scope Bernoulli attack
    d = {**d, "protocol": {"compensation": "predict"},
         "attack": {"probability": 0.4, "max_burst": 1}}  # fmt: skip
    sc = parse_scenario(to_toml(d), GENERATED)
    serial = testudo.design(sc, attacks=True)
    for ex in (pool, dask_executor):
        _same_design(serial, testudo.design(sc, attacks=True, executor=ex))


def _die_once(marker: str, fn, *args):
    """Kill this worker process the first time (the marker file does not exist yet)."""
    if not os.path.exists(marker):
        Path(marker).touch()
        os._exit(17)
    return fn(*args)


def _die_always(fn, *args):
    os._exit(17)


class _Killing(cf.Executor):
    """An executor whose first task (or every task) kills the worker that runs it."""

    def __init__(self, inner: cf.Executor, marker: Path | None) -> None:
        self.inner, self.marker, self.sent = inner, marker, 0

    def submit(self, fn, /, *args):
        self.sent += 1
        if self.marker is None:
            return self.inner.submit(_die_always, fn, *args)
        if self.sent == 1:
            return self.inner.submit(_die_once, str(self.marker), fn, *args)
        return self.inner.submit(fn, *args)


@pytest.mark.process  # worker processes: in make test, not make check
def test_a_killed_workers_task_is_retried_and_the_numbers_stay(pool, dask_executor, tmp_path):
    sc = testudo.load_scenario("formation-wedge").with_overrides(steps=30)
    serial_sim = testudo.simulate(sc, runs=8)
    serial_sweep = testudo.sweep(sc, **SWEEP)
    for k, ex in enumerate((pool, dask_executor)):
        killing = _Killing(ex, tmp_path / f"sim-{k}")
        _same_simulation(serial_sim, testudo.simulate(sc, runs=8, executor=killing))
        assert (tmp_path / f"sim-{k}").exists()  # a worker did die
        killing = _Killing(ex, tmp_path / f"sweep-{k}")
        _same_sweep(serial_sweep, testudo.sweep(sc, **SWEEP, executor=killing))
        assert (tmp_path / f"sweep-{k}").exists()


@pytest.mark.process  # worker processes: in make test, not make check
def test_a_task_that_fails_twice_stops_the_study_naming_it(pool):
    sc = testudo.load_scenario("formation-wedge").with_overrides(steps=20)
    with pytest.raises(
        StudyError, match=r"^simulate: task runs \d+\.\.\d+ failed twice: BrokenProcessPool"
    ):
        testudo.simulate(sc, runs=4, executor=_Killing(pool, None))
    _same_simulation(testudo.simulate(sc, runs=4), testudo.simulate(sc, runs=4, executor=pool))


def test_an_executor_that_is_no_executor_is_refused():
    for call in (
        lambda: testudo.simulate("formation-wedge", runs=2, executor=4),
        lambda: testudo.sweep("formation-wedge", runs=2, executor="dask"),
        lambda: testudo.design("paper-example-1", attacks=True, executor=object()),
    ):
        with pytest.raises(ArgumentError, match=r"^executor: must be a concurrent\.futures"):
            call()


def test_bad_workers_and_dask_flags_are_one_line(capsys):
    argv = ["sweep", "formation-wedge", "--runs", "2", "--steps", "10", "--workers", "-1"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err == "testudo: error: --workers: must be 0 (every core) or more, got -1\n"
    argv = ["simulate", "formation-wedge", "--runs", "2", "--workers", "1", "--dask", "x"]
    assert cli.main(argv) == 2
    assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.slow  # it waits out the 10 s the address is given
def test_a_dask_address_that_does_not_answer_is_one_line(capsys):
    port = free_port()  # nothing listens there
    argv = ["simulate", "formation-wedge", "--runs", "2", "--dask", f"tcp://127.0.0.1:{port}"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"testudo: error: --dask: no Dask scheduler answered at tcp://127.0.0.1:"
                          f"{port} within 10 s") and err.count("\n") == 1  # fmt: skip


def test_without_dask_installed_the_flag_names_the_extra(monkeypatch):
    def missing(name):
        raise ModuleNotFoundError(f"No module named {name!r}")

    monkeypatch.setattr(tasks.importlib, "import_module", missing)
    with (
        pytest.raises(ArgumentError, match=r"pip install 'testudo\[dask\]'"),
        tasks.open_executor(dask="tcp://127.0.0.1:8786"),
    ):
        pass


def test_every_core_and_the_split_of_runs():
    assert tasks.local_workers(0) == os.cpu_count() and tasks.local_workers(3) == 3
    assert tasks.chunks(7, 3) == [(0, 3), (3, 7)]  # no piece of one run
    assert tasks.chunks(1, 4) == [(0, 1)] and tasks.chunks(6, 2) == [(0, 2), (2, 4), (4, 6)]


@pytest.mark.process  # worker processes: in make test, not make check
def test_a_controller_file_travels_to_the_workers_by_its_source(dask_executor):
    sc = testudo.load_scenario("wedge-controller-paper").with_overrides(steps=15)
    assert sc.controller is not None and sc.controller.is_file
    _same_simulation(testudo.simulate(sc, runs=3),
                     testudo.simulate(sc, runs=3, executor=dask_executor))  # fmt: skip


LICENCE = "TESTUDO_TEST_LICENCE"  # what the controller below needs, set here, not on the workers
PICKY = f'''import os

if "{LICENCE}" not in os.environ:
    raise ImportError("no licence on this host")


class Picky:
    def __init__(self, ctx):
        self.m = ctx.m

    def control(self, obs):
        return [0.0] * self.m
'''


@pytest.mark.process  # worker processes: in make test, not make check
def test_a_controller_that_cannot_load_on_a_worker_names_the_worker_and_the_file(
    dask_executor, tmp_path, monkeypatch
):
    monkeypatch.setenv(LICENCE, "1")  # here only: the cluster's workers started before
    (tmp_path / "picky.py").write_text(PICKY)
    text = (Path(__file__).parents[1] / "scenarios" / "wedge-controller-paper.toml").read_text()
    path = tmp_path / "picky.toml"
    path.write_text(text.replace("paper_protocol.py:PaperProtocol", "picky.py:Picky"))
    sc = testudo.load_scenario(path).with_overrides(steps=10)
    testudo.simulate(sc, runs=2)  # it loads and runs here
    with pytest.raises(ScenarioError) as err:
        testudo.simulate(sc, runs=2, executor=dask_executor)
    msg = str(err.value)
    assert msg.startswith("worker ") and "(pid " in msg and "\n" not in msg
    assert f"{tmp_path / 'picky.py'}: the controller fails to load there: ImportError: no " \
        "licence on this host" in msg  # fmt: skip


def test_a_workers_sweep_cells_share_one_draw_of_the_reference_streams():
    sc = testudo.load_scenario("formation-wedge").with_overrides(steps=20)
    first = sweep_engine.shared_draws(sc, 4)
    fresh = batched.reference_draws(sc, range(4))
    for got, want in zip((first.normals, first.uniforms, *first.models),
                         (fresh.normals, fresh.uniforms, *fresh.models), strict=True):  # fmt: skip
        np.testing.assert_array_equal(got, want)
        assert not got.flags.writeable  # shared by the cells: read-only
    assert sweep_engine.shared_draws(sc, 4) is first  # drawn once for the next cells
    other = sweep_engine.shared_draws(sc, 3)  # another study: drawn afresh, the old set dropped
    assert other is not first and other.runs == 3
    assert sweep_engine.shared_draws(sc.with_overrides(seed=sc.run.seed + 1), 3) is not other


def test_the_runs_split_into_equal_pieces_within_the_engines_chunks():
    sc = testudo.load_scenario("paper-example-1-designed").with_overrides(steps=1000)
    big = batched.chunk_runs(sc)
    assert big < 2000 // 4  # several engine chunks: the pieces cross their borders
    assert api_simulate.run_pieces(sc, 2000) == [(lo, lo + 250) for lo in range(0, 2000, 250)]
    for runs in (1, 2, 13, big + 1, 3 * big + 7):
        pieces = api_simulate.run_pieces(sc, runs)
        assert [lo for lo, _ in pieces] == [0] + [hi for _, hi in pieces[:-1]]
        assert pieces[-1][1] == runs and all(hi - lo <= big for lo, hi in pieces)
        alone = [lo for lo, hi in pieces if hi - lo == 1]
        assert alone == ([0] if runs == 1 else [runs - 1] if runs % big == 1 else [])


@pytest.mark.process  # worker processes: in make test, not make check
def test_the_one_run_chunk_of_the_serial_study_stays_alone(pool, monkeypatch):
    sc = testudo.load_scenario("paper-example-1-designed").with_overrides(steps=40)
    frame = "leader"
    # The case it guards: run 6 alone is not run 6 in a batch of two, in the last bit.
    one = batched.simulate_batch(sc, 1, first_run=6, frame=frame).ms[0]
    assert not np.array_equal(one, batched.simulate_batch(sc, 2, first_run=5, frame=frame).ms[1])
    for module in (batched, api_simulate):  # engine chunks of 3 runs: 7 runs end in one alone
        monkeypatch.setattr(module, "chunk_runs", lambda _sc: 3)
    assert api_simulate.run_pieces(sc, 7)[-1] == (6, 7)
    _same_simulation(testudo.simulate(sc, runs=7, frame=frame),
                     testudo.simulate(sc, runs=7, frame=frame, executor=pool))  # fmt: skip


@pytest.mark.process  # worker processes: in make test, not make check
def test_every_side_of_a_study_runs_its_blas_on_one_thread(pool):
    """Serial and workers alike (testudo.api.tasks.BLAS_THREADS): a second BLAS thread only
    spins on the engine's narrow products, and a worker's would take the other's core."""
    before = blas_threads()
    seen: set[int] = set()
    sc = testudo.load_scenario("paper-example-1").with_overrides(steps=10)
    testudo.simulate(sc, runs=3, on_progress=lambda _d, _t: seen.add(blas_threads()))
    testudo.sweep(sc, **SWEEP, on_cell=lambda: seen.add(blas_threads()))
    assert seen == {tasks.BLAS_THREADS} == {1}
    assert blas_threads() == before  # the caller's own count, restored after the study
    assert {pool.submit(blas_threads).result() for _ in range(4)} == {1}  # for life
    with cf.ProcessPoolExecutor(1) as plain:  # any executor: each task under the limit
        assert plain.submit(blas_threads).result() == before
        assert tasks.run_tasks([tasks.Task("t", blas_threads, ())] * 2, plain) == [1, 1]
