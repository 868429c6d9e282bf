"""The state corpus (issue 12, item 2): the compiled step solves every state, agrees with Clarabel, passes KKT.

The ordinary suite builds and checks the representative sample (``CorpusSpec.sample()``: ~36 k states, every
closed-loop source, every kink sweep at a coarser step, the issue's known failing state) in well under two
minutes. The full corpus (>= 10^6 states) runs only when selected: ``pytest -m corpus tests/test_corpus.py``.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from hil_sim.corpus import (
    KINKS,
    KNOWN_FAILING,
    SWEEPS,
    CheckSpec,
    Corpus,
    CorpusSpec,
    build_corpus,
    check_corpus,
    main,
    reference_check,
    run_solver,
    stratified,
    summarize,
)
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.solver import StepResult
from sdhl_runtime.state import from_mapping

from _solvers import ROOT, TEST_BUILD, ensure

DATA = ROOT.parent / "shared" / "data"
CHECK = CheckSpec.sample()
SOLVERS = ["sdhl_n50"] + [SdhlConfig(controller=c).with_nodes(n).solver_name for c, n, _ in CHECK.subsets]


def _data_dir():
    return DATA if DATA.is_dir() else ROOT / "build" / "no-shared-data"


@pytest.fixture(scope="module")
def sample() -> Corpus:
    ensure(SdhlConfig())
    return build_corpus(CorpusSpec.sample(), build_dir=TEST_BUILD, data_dir=_data_dir(), workers=1, progress=False)


@pytest.fixture(scope="module")
def checked(sample: Corpus) -> dict:
    return check_corpus(sample, build_dir=TEST_BUILD, spec=CHECK, progress=False)


def _failures_message(entry: dict) -> str:
    lines = [f"{entry['solver']}: {entry['failures']} of {entry['states']} states failed; statuses {entry['status']}",
             f"by source: { {k: v['failures'] for k, v in entry['by_source'].items() if v['failures']} }",
             f"by kink: { {k: v['failures'] for k, v in entry['by_kink'].items() if v['failures']} }",
             f"reproduce with `{entry['examples'][0]['reproduce'] if entry['examples'] else ''}` on:"]
    lines += [f"  {e['why']} ({e['origin']}): {json.dumps(e['state'])}" for e in entry["examples"][:5]]
    return "\n".join(lines)


def test_sample_covers_every_source_and_kink(sample: Corpus):
    counts = sample.counts_by_source()
    expected = ["paper_grid", "fault_campaign", "known"] + [f"sweep:{name}" for name in SWEEPS]
    for name in expected:
        assert counts.get(name, 0) > 0, (name, counts)
    assert 20_000 <= len(sample) <= 50_000, counts
    assert set(sample.manifest["kinks"]) == set(KINKS)
    assert all(n > 1_000 for n in sample.manifest["kinks"].values()), sample.manifest["kinks"]
    # both followers, plans present for follower 2, the hinge kink swept through in 1 cm steps
    k = sample.fields["follower_index"]
    assert set(np.unique(k)) == {1, 2}
    assert (sample.n_plan[k == 2] > 0).any()
    hinge = sample.fields["gap_pred"][sample.source == sample.sources.index("sweep:hinge")]
    assert np.allclose(np.unique(hinge), 13.0 + np.arange(-50, 51) * 0.01)
    known = [from_mapping(m) for m in KNOWN_FAILING]
    states = set(sample.states(np.flatnonzero(sample.source == sample.sources.index("known"))))
    assert set(known) <= states


def test_sample_has_the_human_and_replay_streams(sample: Corpus):
    if not DATA.is_dir():
        pytest.skip(f"no shared data at {DATA}: the human and replay grids need the recorded pairs")
    counts = sample.counts_by_source()
    for name in ("human_grid:ngsim", "human_grid:astazero", "replay_grid"):
        assert counts.get(name, 0) > 500, (name, counts)


def test_corpus_is_deterministic_and_round_trips(sample: Corpus, tmp_path):
    spec, config = CorpusSpec.sample(), SdhlConfig()
    for name, sweep in SWEEPS.items():
        a, b = sweep(spec, config), sweep(spec, config)
        np.testing.assert_array_equal(a.x, b.x, err_msg=name)
        np.testing.assert_array_equal(a.plan, b.plan, err_msg=name)
    sample.save(tmp_path)
    back = Corpus.load(tmp_path)
    assert back.sources == sample.sources and back.origins == sample.origins
    for name, col in sample.fields.items():
        np.testing.assert_array_equal(back.fields[name], col, err_msg=name)
    np.testing.assert_array_equal(back.plan, sample.plan)
    assert back.manifest["by_source"] == sample.counts_by_source()
    idx = stratified(sample, 200)
    assert list(back.states(idx)) == [sample.state(int(i)) for i in idx]
    # a state's JSON is `sdhl solve --state` input and gives back the very same state
    for i in idx[:50]:
        assert from_mapping(json.loads(json.dumps(sample.state_json(int(i))))) == sample.state(int(i))


@pytest.mark.parametrize("solver", SOLVERS)
def test_every_sample_state_solves(checked: dict, solver: str):
    entry = next(s for s in checked["solvers"] if s["solver"] == solver)
    assert entry["states"] > 0
    assert entry["failures"] == 0, _failures_message(entry)


def test_both_followers_and_every_source_in_the_subsets(checked: dict, sample: Corpus):
    for entry in checked["solvers"]:
        assert set(entry["by_source"]) == set(sample.sources), entry["solver"]


def test_kkt_residual_and_solver_are_reported_and_small(checked: dict):
    assert {"kkt_residual", "solver"} <= set(StepResult._fields)
    for entry in checked["solvers"]:
        k = entry["kkt_residual"]
        assert k["reported"], entry["solver"]
        assert k["over_tol"] == 0, (entry["solver"], k, _failures_message(entry))
        assert entry["backup_solver"]["reported"], entry["solver"]
        assert entry["backup_solver"]["uses"] is not None


def test_sample_matches_clarabel(checked: dict):
    ref = checked["reference"]
    assert ref["sampled"] >= CHECK.reference
    assert ref["compared"] == ref["sampled"] or checked["solvers"][0]["failures"] > 0
    examples = "\n".join(f"  {e['why']} ({e['origin']}): {json.dumps(e['state'])}" for e in ref["examples"][:5])
    assert ref["mismatches"] == 0, f"{ref['mismatches']} states differ from Clarabel:\n{examples}"
    assert ref["reference_not_solved"] == 0
    assert len(ref["by_source"]) == len(checked["corpus"]["by_source"])


def test_known_failing_state_solves():
    from _solvers import controller

    ctrl = controller(SdhlConfig())
    for m in KNOWN_FAILING:
        r = ctrl.step(from_mapping(m))
        assert r.ok, (r.status, r.iterations, json.dumps(m))


def test_checker_reports_failures_with_reproducible_states(sample: Corpus, tmp_path):
    """A step that fails on the hinge kink is caught, counted by source and kink, and its states come back as
    `sdhl solve --state` input that reproduces them exactly."""
    from _solvers import controller

    real = controller(SdhlConfig())

    class FailsAtTheKink:
        def step(self, s):
            r = real.step(s)
            if 12.95 <= s.gap_pred <= 13.05:
                return r._replace(status="fallback:max_iter")
            return r

    idx = stratified(sample, 3_000)
    run = run_solver(sample, idx, SdhlConfig(), TEST_BUILD, progress=False, controller=FailsAtTheKink())
    honest = run_solver(sample, idx, SdhlConfig(), TEST_BUILD, progress=False, controller=real)
    gap = sample.fields["gap_pred"][idx]
    at_kink = (gap >= 12.95) & (gap <= 13.05)
    assert at_kink.sum() > 100
    bad = run.failed()
    assert bad[at_kink].all()
    np.testing.assert_array_equal(bad[~at_kink], honest.failed()[~at_kink])  # the real step's own failures
    expected = int(bad.sum())
    ref = reference_check(sample, run, idx[:20], progress=False)
    summary = summarize(sample, [run], ref, sample.kinks(), max_examples=5)
    entry = summary["solvers"][0]
    assert entry["failures"] == expected and not summary["ok"]
    assert entry["by_kink"]["hinge"]["failures"] >= int(at_kink.sum())
    assert entry["status"]["fallback:max_iter"] >= int(at_kink.sum())
    assert sum(v["failures"] for v in entry["by_source"].values()) == expected
    for e in entry["examples"]:
        s = from_mapping(json.loads(json.dumps(e["state"])))
        assert s == sample.state(e["index"])
        assert e["reproduce"].startswith("sdhl solve --state")


def test_reference_check_catches_a_wrong_solution(sample: Corpus):
    """A solution 1e-4 off Clarabel's is a mismatch, and the independent certificate says which one is off."""
    from _solvers import controller

    real = controller(SdhlConfig())

    class Off:
        def step(self, s):
            r = real.step(s)
            u = tuple(min(max(x - 1e-4, -5.0), 3.0) for x in r.U)
            return r._replace(u0=u[0], U=u)

    idx = stratified(sample, 40)
    run = run_solver(sample, idx, SdhlConfig(), TEST_BUILD, progress=False, controller=Off())
    ref = reference_check(sample, run, idx, progress=False)
    bad = ref.mismatched()
    assert bad.sum() >= 0.9 * ref.compiled_ok.sum()
    assert np.all(ref.py_kkt[bad] > ref.ref_kkt[bad])  # the shifted solution is the one off, not Clarabel's
    summary = summarize(sample, [run], ref, sample.kinks(), max_examples=3)
    assert not summary["ok"] and summary["reference"]["mismatches"] == int(bad.sum())
    assert "Clarabel's" in summary["reference"]["examples"][0]["why"]


def test_cli_check_prints_the_summary_and_exit_status(sample: Corpus, tmp_path, capsys):
    small = sample.select(stratified(sample, 400))
    small.save(tmp_path)
    code = main(["check", "--out", str(tmp_path), "--preset", "sample", "--reference", "30", "--build-dir",
                 str(TEST_BUILD), "--no-progress", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == (0 if summary["ok"] else 1)
    assert summary["corpus"]["states"] == len(small)
    assert summary["reference"]["sampled"] >= 30
    assert (tmp_path / "check.json").exists() and (tmp_path / "check.md").exists()
    assert (tmp_path / "failures.jsonl").exists()
    assert main(["check", "--out", str(tmp_path / "nothing"), "--sample", "0"]) == 2


# -- the full corpus (benchmark / CI job) ---------------------------------------------------------------------


@pytest.fixture
def corpus_selected(request) -> None:
    """The full corpus takes minutes: it runs only when ``-m corpus`` selects it (run.sh's ``-m "not vcan"``
    does not)."""
    expr = request.config.getoption("markexpr") or ""
    if not re.search(r"(?<!not )\bcorpus\b", expr):
        pytest.skip("the full state corpus runs with `pytest -m corpus tests/test_corpus.py`")


@pytest.mark.corpus
def test_full_corpus(corpus_selected):
    """>= 10^6 states: every one solves (50 nodes), the subsets on 10/200/1000 nodes and the baseline solve,
    >= 10^4 stratified states match Clarabel to 1e-6, every solution passes the KKT check."""
    out = ROOT / "build" / "corpus"
    ensure(SdhlConfig())
    corpus = build_corpus(CorpusSpec.full(), build_dir=TEST_BUILD, data_dir=_data_dir(), workers=2, progress=True)
    corpus.save(out)
    summary = check_corpus(corpus, build_dir=TEST_BUILD, spec=CheckSpec(), progress=True, out=out)
    (out / "check.json").write_text(json.dumps(summary, indent=2) + "\n")
    assert len(corpus) >= 1_000_000, corpus.counts_by_source()
    assert summary["reference"]["sampled"] >= 10_000
    for entry in summary["solvers"]:
        assert entry["failures"] == 0, _failures_message(entry)
    ref = summary["reference"]
    assert ref["mismatches"] == 0, ref["examples"][:3]
    assert summary["ok"]
