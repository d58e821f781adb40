"""Evidence records of the result-producing commands (cageverify.records), on small real runs.

Every test works in a temporary root holding a copy of the cageverify package
(records fingerprint code where the package lies, and every path must be inside
the root), with the current folder set to it, as the command line runs.
"""

from __future__ import annotations

import json
import random
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from cageverify import evidence as ev
from cageverify import prover, records, report
from cageverify import spec as specmod
from cageverify.audit import CHECKS, AuditReport, Violation
from cageverify.audit import audit as run_audit
from cageverify.campaign.results import AdversarialCampaign, NaturalisticCampaign, NcapCampaign
from cageverify.errors import InputError
from cageverify.evidence import Kind, State, Verdict
from cageverify.spec import CageSpec

REPO = Path(__file__).resolve().parent.parent
ARGV0 = "/somewhere/.venv/bin/cageverify"


@pytest.fixture
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A root with the package copied in, the current folder, and where records look for code."""
    shutil.copytree(REPO / "cageverify", tmp_path / "cageverify",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (tmp_path / "specs").mkdir()
    shutil.copy(REPO / "tests" / "specs" / "clean.toml", tmp_path / "specs" / "clean.toml")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(records.common, "package_dir", lambda: tmp_path / "cageverify")
    return tmp_path


def bundled(root: Path) -> CageSpec:
    """The paper's spec, loaded from the root's copy of the package."""
    return specmod.load(root / "cageverify" / "specs" / "kuutti2021.toml")


def write_case(root: Path, cites: dict[str, str], name: str = "case.toml") -> Path:
    """A minimal well-formed case: G0 supported by one solution per citation; ``cites`` maps
    each citation (EV-id or EV-id#check) to the kind of its record."""
    lines = ['schema = 1', 'title = "records under test"', ""]
    kinds: dict[str, str] = {}
    for c, k in cites.items():
        kinds.setdefault(c.partition("#")[0], k)
    for rid, k in kinds.items():
        lines += ["[[evidence]]", f'id = "{rid}"', f'kind = "{k}"', 'text = "a record"', ""]
    sns = [f"Sn{i}" for i in range(len(cites))]
    lines += ["[[goal]]", 'id = "G0"', 'text = "the claim"', f"supported_by = {json.dumps(sns)}", ""]
    for sn, c in zip(sns, cites, strict=True):
        lines += ["[[solution]]", f'id = "{sn}"', 'text = "a solution"', f"evidence = {json.dumps([c])}", ""]
    path = root / name
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def solution_states(res: report.CheckResult, cites: Sequence[str]) -> dict[str, str]:
    return {c: res.statuses[f"Sn{i}"].state.value for i, c in enumerate(cites)}


def reload(root: Path, rec: ev.Evidence, evidence_dir: Path) -> ev.Evidence:
    """The record as written, read back (and the file is where the report looks)."""
    back = ev.load(ev.record_path(evidence_dir, rec.id))
    assert back == rec
    return back


# ------------------------------------------------------------------ prove


def test_prove_of_the_clean_spec_records_every_obligation_and_the_ledger(root: Path) -> None:
    spec = specmod.load("specs/clean.toml")
    rep = prover.prove(spec)
    prover.write_ledger(rep, spec, root / "proofs" / "clean")
    argv = [ARGV0, "prove", "specs/clean.toml", "--ledger", "proofs/clean", "--evidence", "evidence"]
    rec = records.prove(root / "evidence", rep, spec, ledger_dir=Path("proofs/clean"), command=argv)
    reload(root, rec, root / "evidence")
    assert rec.id == f"EV-prove-{spec.name}" and rec.kind is Kind.PROVE
    assert rec.verdict is Verdict.PASS
    assert [c.name for c in rec.checks] == [r.id for r in rep.results]
    assert all(c.verdict is Verdict.PASS and c.detail == "" for c in rec.checks)
    assert rec.figures["proved"] == len(rep.results) and rec.figures["refuted"] == 0
    assert rec.figures["errors"] == 0 and rec.figures["unknown"] == 0
    assert rec.run.command == ("cageverify", *argv[1:]) and rec.recheck == rec.run.command
    arts = {a.path for a in rec.artefacts}
    assert "proofs/clean/ledger.json" in arts
    assert {f"proofs/clean/smtlib/{r.id}.smt2" for r in rep.results} <= arts
    assert {r: fp.path for r, fp in rec.about.items()} == {
        "spec": "specs/clean.toml", "code.rules": "cageverify/rules.py", "code.spec": "cageverify/spec.py",
        "code.ops": "cageverify/ops.py", "code.prover": "cageverify/prover"}
    assert ev.status(rec, root).state is State.SUPPORTED


def test_a_prove_record_goes_stale_on_its_own_code_only(root: Path) -> None:
    spec = specmod.load("specs/clean.toml")
    rec = records.prove(root / "evidence", prover.prove(spec), spec, command=["cageverify", "prove"])
    with (root / "cageverify" / "sim" / "dynamics.py").open("a") as f:
        f.write("\n# an unrelated edit\n")
    (root / "README.md").write_text("unrelated\n")
    assert ev.status(rec, root).state is State.SUPPORTED
    with (root / "cageverify" / "prover" / "engine.py").open("a") as f:
        f.write("\n# an edit of the prover\n")
    st = ev.status(rec, root)
    assert st.state is State.STALE
    assert [c.role for c in st.changes] == ["code.prover"]


def test_prove_of_the_bundled_spec_fails_on_continuity_and_the_case_says_so(root: Path) -> None:
    spec = bundled(root)
    (root / "proofs" / "kuutti2021").mkdir(parents=True)
    shutil.copy(REPO / "proofs" / "kuutti2021" / "cages.png", root / "proofs" / "kuutti2021" / "cages.png")
    rep = prover.prove(spec)
    rec = records.prove(root / "evidence", rep, spec, command=["cageverify", "prove"])
    assert rec.id == "EV-prove-kuutti2021"
    assert rec.verdict is Verdict.FAIL and rec.figures["refuted"] == 1
    cont = rec.check("TH.continuity")
    assert cont is not None and cont.verdict is Verdict.FAIL
    assert "TH.metric=8/5" in cont.detail and "left=1/5" in cont.detail
    assert rec.about["spec"].path == "cageverify/specs/kuutti2021.toml"
    png = [a for a in rec.artefacts if a.path == "proofs/kuutti2021/cages.png"]
    assert len(png) == 1 and "kuutti2021" in png[0].caption
    cites = ["EV-prove-kuutti2021#TH.range", "EV-prove-kuutti2021#TH.continuity"]
    res = report.check(write_case(root, dict.fromkeys(cites, "prove")), root / "evidence", root)
    assert solution_states(res, cites) == {cites[0]: "supported", cites[1]: "failed"}
    assert any("Sn1 failed" in f and "TH.metric=8/5" in f for f in res.failures)


def test_prove_refuses_a_spec_outside_the_root_changed_or_not_proved(root: Path, tmp_path_factory:
                                                                     pytest.TempPathFactory) -> None:
    elsewhere = tmp_path_factory.mktemp("elsewhere") / "clean.toml"
    shutil.copy(root / "specs" / "clean.toml", elsewhere)
    spec = specmod.load(elsewhere)
    rep = prover.prove(spec, only=lambda oid: oid == "TH.range")
    with pytest.raises(InputError, match=r"not inside the root") as e:
        records.prove(root / "evidence", rep, spec, command=["cageverify", "prove"])
    assert str(elsewhere) in str(e.value) and "\n" not in str(e.value)
    local = specmod.load("specs/clean.toml")
    with (root / "specs" / "clean.toml").open("a") as f:
        f.write("\n# edited after loading\n")
    with pytest.raises(InputError, match=r"specs/clean.toml: spec: changed since it was loaded"):
        records.prove(root / "evidence", prover.prove(local, only=lambda o: o == "TH.range"), local,
                      command=["cageverify", "prove"])
    with pytest.raises(InputError, match=r"another spec"):
        records.prove(root / "evidence", prover.prove(bundled(root), only=lambda o: o == "TH.range"),
                      specmod.load("specs/clean.toml"), command=["cageverify", "prove"])
    assert not (root / "evidence").exists()


def test_code_roles_name_modules_by_where_they_lie(root: Path) -> None:
    """A module cites its file, a package its folder, init_of a package's __init__.py alone, all
    under package_dir (here the root's copy); a module outside the package is a bug, not a role."""
    import json as stdlib_json

    from cageverify import ops
    from cageverify.errors import InternalError
    from cageverify.prover import engine
    from cageverify.records.common import code_roles

    base = root / "cageverify"
    assert code_roles(ops, prover, engine, init_of=[prover]) == {
        "code.ops": base / "ops.py", "code.prover": base / "prover", "code.prover.engine": base / "prover" / "engine.py",
        "code.prover.__init__": base / "prover" / "__init__.py"}
    with pytest.raises(InternalError, match="init_of takes packages"):
        code_roles(init_of=[ops])
    with pytest.raises(InternalError, match="not part of the running cageverify package"):
        code_roles(stdlib_json)


def test_normalise_command_names_the_tool_not_where_it_is_installed() -> None:
    assert records.normalise_command([ARGV0, "prove"]) == ("cageverify", "prove")
    assert records.normalise_command(["/x/cageverify/cli.py", "rss"]) == ("cageverify", "rss")
    assert records.normalise_command(["/x/cageverify/cli/__main__.py", "rss"]) == ("cageverify", "rss")
    assert records.normalise_command(["python", "-m", "pytest"]) == ("python", "-m", "pytest")
    assert records.normalise_command(["/x/cli.py", "a"]) == ("/x/cli.py", "a")
    with pytest.raises(InputError):
        records.normalise_command([])


# ------------------------------------------------------------------ check-ledger


def test_check_ledger_records_each_query_and_a_tampered_file_fails(root: Path) -> None:
    spec = specmod.load("specs/clean.toml")
    rep = prover.prove(spec, only=lambda o: o.startswith("TH."))
    ledger = root / "proofs" / "clean"
    prover.write_ledger(rep, spec, ledger)
    checks = prover.check_ledger(ledger, solvers=("z3",))
    rec = records.check_ledger(root / "evidence", checks, Path("proofs/clean"),
                               command=["cageverify", "check-ledger", "proofs/clean"])
    reload(root, rec, root / "evidence")
    assert rec.id == "EV-check-ledger-clean" and rec.kind is Kind.CHECK_LEDGER
    assert rec.verdict is Verdict.PASS and [c.name for c in rec.checks] == [r.id for r in rep.results]
    assert rec.figures == {"queries": len(rep.results), "agreed": len(rep.results), "disagreed": 0}
    assert set(rec.about) == {"ledger", "smtlib", "code.prover.__init__", "code.prover.ledger",
                             "code.prover.engine"}
    smt = ledger / "smtlib" / "TH.range.smt2"
    smt.write_text(smt.read_text() + "\n; tampered\n")
    assert ev.status(rec, root).state is State.STALE
    rec2 = records.check_ledger(root / "evidence", prover.check_ledger(ledger, solvers=("z3",)), ledger,
                                command=["cageverify", "check-ledger", "proofs/clean"])
    assert rec2.verdict is Verdict.FAIL
    bad = rec2.check("TH.range")
    assert bad is not None and bad.verdict is Verdict.FAIL and "SHA-256" in bad.detail
    assert records.check_ledger(root / "ev2", [], ledger, command=["cageverify"]).verdict is Verdict.FAIL


# ------------------------------------------------------------------ audit


def _trace(root: Path, steps: int = 250) -> Path:
    from cageverify.sim.policies import IDMPolicy
    from cageverify.sim.rollout import rollout
    from cageverify.sim.vector import SimConfig

    rows = rollout(IDMPolicy(), seeds=[3], spec=bundled(root), config=SimConfig(episode_steps=steps),
                   trace_dir=root / "traces")
    assert rows[0].trace is not None
    return Path(rows[0].trace)


def test_audit_records_the_counts_and_the_traces(root: Path) -> None:
    trace = _trace(root)
    reports = [run_audit(trace)]
    assert reports[0].clean
    rec = records.audit(root / "evidence", reports, spec=None, command=["cageverify", "audit", str(trace)])
    reload(root, rec, root / "evidence")
    assert rec.id == "EV-audit" and rec.kind is Kind.AUDIT and rec.verdict is Verdict.PASS
    assert [c.name for c in rec.checks] == list(CHECKS)
    assert rec.figures["traces"] == 1 and rec.figures["rows"] == reports[0].rows > 0
    assert rec.figures["violations"] == 0 and rec.figures["violations.collision"] == 0
    assert [a.path for a in rec.artefacts] == [trace.relative_to(root).as_posix()]
    assert "spec" not in rec.about  # the traces carry their spec
    spec = bundled(root)
    with_spec = records.audit(root / "ev2", [run_audit(trace, spec)], spec=spec, command=["cageverify"])
    assert with_spec.about["spec"].path == "cageverify/specs/kuutti2021.toml"


def test_audit_with_a_digest_list_cites_it_instead_of_the_traces(root: Path) -> None:
    trace = _trace(root)
    rel = trace.relative_to(root).as_posix()
    rec = records.audit(root / "evidence", [run_audit(trace)], spec=None, command=["cageverify", "audit", rel],
                        digests="campaigns/x/audit.json")
    reload(root, rec, root / "evidence")
    assert [(a.path, a.lists) for a in rec.artefacts] == [("campaigns/x/audit.json", True)]
    doc = json.loads((root / "campaigns" / "x" / "audit.json").read_text(encoding="utf-8"))
    (row,) = doc["files"]
    assert row["path"] == rel and row["sha256"] == ev.sha256_file(trace)
    assert row["clean"] is True and row["rows"] == rec.figures["rows"] and row["violations"] == {}
    assert row["collisions"] == 0 and "interventions" in row
    assert ev.status(rec, root).state is State.SUPPORTED
    trace.unlink()  # a fresh clone: the trace is not kept, the record still stands
    st = ev.status(rec, root)
    assert st.state is State.SUPPORTED and st.notes
    trace.write_bytes(b"regenerated differently")
    assert ev.status(rec, root).state is State.STALE


def test_an_audit_finding_fails_the_record_with_where_it_was(root: Path) -> None:
    trace = _trace(root)
    rel = trace.relative_to(root).as_posix()
    clean = run_audit(trace)
    dirty = AuditReport(rel, rows=10, counts={**dict.fromkeys(CHECKS, 0), "collision": 1},
                        violations=[Violation("collision", 7, 0.28, {"gap_m": 0.0})])
    rec = records.audit(root / "evidence", [clean, dirty], spec=None, command=["cageverify", "audit"])
    assert rec.verdict is Verdict.FAIL and rec.figures["clean"] == 1 and rec.figures["violations.collision"] == 1
    c = rec.check("collision")
    assert c is not None and c.verdict is Verdict.FAIL
    assert c.detail == f"1 steps in 1 of 2 traces; first: {rel} step 7 (t = 0.28 s)"
    assert all(x.verdict is Verdict.PASS for x in rec.checks if x.name != "collision")
    with pytest.raises(InputError, match="no trace"):
        records.audit(root / "evidence", [], spec=None, command=["cageverify", "audit"])


# ------------------------------------------------------------------ train


TINY = ('name = "tiny"\nepisodes = 2\nnum_envs = 2\nepisode_steps = 200\nwarmup_steps = 100\n'
        'replay_size = 1000\n')


def _metrics(returns: Sequence[float], collide: Sequence[int] = ()) -> str:
    return "".join(json.dumps({"episode": i, "charts/episode_return": r, "charts/collision": i in collide,
                               "charts/env_steps": 100 * (i + 1)}) + "\n" for i, r in enumerate(returns))


def test_train_records_a_real_short_run(root: Path) -> None:
    from cageverify.train import config as cfgmod
    from cageverify.train.trainer import main

    cfg_path = root / "training" / "tiny.toml"
    cfg_path.parent.mkdir()
    cfg_path.write_text(TINY)
    run = root / "runs" / "tiny"
    main(cfgmod.load(cfg_path), run)
    argv = ["cageverify", "train", "training/tiny.toml", "-o", "runs/tiny", "--evidence", "evidence"]
    rec = records.train(root / "evidence", run, Path("training/tiny.toml"), command=argv)
    reload(root, rec, root / "evidence")
    assert rec.id == "EV-train-tiny" and rec.kind is Kind.TRAIN
    assert rec.figures["episodes"] == 2 and rec.figures["reached_95pct"] is False
    assert "episodes_to_95pct" not in rec.figures
    opt = rec.check("optimum_95")
    assert opt is not None and opt.verdict is Verdict.FAIL and "fewer episodes than the window" in opt.detail
    assert rec.verdict is Verdict.FAIL
    assert {a.path for a in rec.artefacts} == {"runs/tiny/policy/policy.pt", "runs/tiny/policy/policy.json",
                                               "runs/tiny/metrics.jsonl"}
    assert {r: fp.path for r, fp in rec.about.items()} == {"config": "training/tiny.toml",
                                                            "spec": "cageverify/specs/kuutti2021.toml"}
    assert ev.status(rec, root).state is State.FAILED


def test_train_figures_follow_the_metrics(root: Path) -> None:
    run = root / "run"
    (run / "policy").mkdir(parents=True)
    (run / "policy" / "policy.pt").write_bytes(b"weights")
    (run / "policy" / "policy.json").write_text("{}")
    (run / "config.json").write_text(json.dumps({"seed": 4}))
    (run / "curves.png").write_bytes(b"\x89PNG not really")
    (root / "c.toml").write_text('name = "ddpg_sc"\n')
    # the 10-episode moving average first reaches 7125 at episode 12: (8 x 7000 + 7500 + 7800) / 10
    returns = [7000.0] * 10 + [7500.0, 7800.0, 7200.0]
    (run / "metrics.jsonl").write_text(_metrics(returns, collide=[1, 4]))
    rec = records.train(root / "evidence", run, root / "c.toml", command=["cageverify", "train", "c.toml"])
    assert rec.id == "EV-train-ddpg_sc" and rec.verdict is Verdict.PASS
    assert rec.figures["episodes_to_95pct"] == 12 and rec.figures["env_steps_to_95pct"] == 1200
    assert rec.figures["collisions_in_training"] == 2 and rec.figures["seed"] == 4
    assert rec.figures["final_return"] == round(sum(returns[-10:]) / 10, 2)
    nc = rec.check("no_training_collision")
    assert nc is not None and nc.verdict is Verdict.FAIL and nc.detail.startswith("2 of 13")
    png = [a for a in rec.artefacts if a.path == "run/curves.png"]
    assert len(png) == 1 and "seed 4" in png[0].caption
    (run / "metrics.jsonl").write_text(_metrics([7000.0] * 12))
    low = records.train(root / "evidence", run, root / "c.toml", command=["cageverify", "train"])
    assert low.verdict is Verdict.FAIL and "best 7000" in low.failure_detail()
    (run / "metrics.jsonl").write_text("{not json\n")
    with pytest.raises(InputError, match=r"metrics\.jsonl: not readable"):
        records.train(root / "evidence", run, root / "c.toml", command=["cageverify", "train"])


def test_episodes_to_95pct_agrees_with_the_results_page() -> None:
    from cageverify.train.results import _to95

    rng = random.Random(0)
    for _ in range(200):
        n = rng.randint(1, 40)
        returns = [rng.choice([6000.0, 7100.0, 7125.0, 7300.0, 7500.0]) for _ in range(n)]
        rows: list[dict[str, Any]] = [{"charts/episode_return": r, "charts/env_steps": 0, "charts/wall_s": 0.0}
                                      for r in returns]
        theirs = _to95(rows)
        assert records.runs._to95(returns) == (None if theirs is None else theirs[0]), returns


# ------------------------------------------------------------------ campaigns


def test_a_tiny_naturalistic_campaign_is_recorded_and_supports_its_claim(root: Path) -> None:
    from cageverify.campaign import naturalistic, policies

    spec = bundled(root)
    out = root / "campaigns" / "nat"
    rows = naturalistic.evaluate([policies.parse("idm")], spec, out, episodes=1, shard_size=1)
    argv = ["cageverify", "evaluate", "naturalistic", "idm", "-o", "campaigns/nat", "--episodes", "1"]
    rec = records.naturalistic(root / "evidence", NaturalisticCampaign.read(out), cage_enabled=False, spec=spec, command=argv)
    reload(root, rec, root / "evidence")
    assert rec.id == "EV-naturalistic" and rec.kind is Kind.EVALUATE_NATURALISTIC
    collided = rows[0]["metrics"]["collisions"]
    assert rec.verdict is (Verdict.FAIL if collided else Verdict.PASS)
    assert [(c.name, c.verdict) for c in rec.checks] == [("idm", rec.verdict)]
    assert {a.path for a in rec.artefacts} == {*(f"campaigns/nat/table.{x}" for x in ("md", "csv", "json")),
                                               "campaigns/nat/headway.png", "campaigns/nat/campaign.json"}
    assert [a.caption for a in rec.artefacts if a.path.endswith(".png")] != [""]
    assert {r: fp.path for r, fp in rec.about.items()} == {
        "spec": "cageverify/specs/kuutti2021.toml", "scenarios": "cageverify/campaigns/naturalistic.toml",
        "code.sim": "cageverify/sim", "code.campaign.naturalistic": "cageverify/campaign/naturalistic.py",
        "code.kernel": "cageverify/kernel.py", "code.graph": "cageverify/graph.py"}  # the simulator's compiled step
    (t,) = rec.tables
    assert t.columns[:3] == ("policy", "source", "min x_rel [m]") and t.columns[-1] == "episodes"
    ours, paper = t.rows
    assert ours[:2] == ("idm", "ours") and ours[-1] == 1
    assert ours[2] == round(rows[0]["metrics"]["min_gap_m"], 3)
    assert paper[:2] == ("idm", "paper: IPG Driver") and paper[2] == 10.737
    res = report.check(write_case(root, {"EV-naturalistic": "evaluate.naturalistic"}), root / "evidence", root)
    assert res.statuses["Sn0"].state.value == ("failed" if collided else "supported")
    with pytest.raises(InputError, match="cages disabled, not as recorded"):
        records.naturalistic(root / "evidence", NaturalisticCampaign.read(out), cage_enabled=True, spec=spec, command=argv)
    with pytest.raises(InputError, match="about a spec"):
        records.naturalistic(root / "evidence", NaturalisticCampaign.read(out), cage_enabled=False,
                             spec=specmod.load("specs/clean.toml"), command=argv)


def test_a_caged_naturalistic_campaign_has_its_own_id_and_the_intervention_rate(root: Path) -> None:
    from cageverify.campaign import naturalistic, policies

    spec = bundled(root)
    out = root / "campaigns" / "nat-caged"
    rows = naturalistic.evaluate([policies.parse("idm")], spec, out, cage_enabled=True, episodes=1,
                                 shard_size=1, traces=False)
    rec = records.naturalistic(root / "evidence", NaturalisticCampaign.read(out), cage_enabled=True, spec=None,
                               command=["cageverify", "evaluate", "naturalistic", "idm", "--cage"])
    assert rec.id == "EV-naturalistic-caged" and rec.title == "Naturalistic test, cages enabled"
    assert rec.figures["interventions"] == rows[0]["interventions"]
    assert rec.figures["intervention_rate"] == round(rows[0]["interventions"] / rows[0]["steps"], 8)
    assert rec.about["code.rules"].path == "cageverify/rules.py"
    assert rec.about["spec"].path == "cageverify/specs/kuutti2021.toml"  # the bundled default, in the root


def test_an_adversarial_campaign_records_the_policy_weights_and_figures(root: Path) -> None:
    from cageverify.campaign import adversarial, policies

    pol = root / "pol" / "ddpg_sc" / "seed0" / "policy"
    shutil.copytree(REPO / "training" / "runs" / "ddpg_sc" / "seed0" / "policy", pol)
    out = root / "campaigns" / "adv"
    rows = adversarial.evaluate([policies.parse("pol/ddpg_sc/seed0/policy")], out, speed_ranges=["low"],
                                adversaries=1, episodes=2, config={"episode_steps": 100, "num_envs": 1})
    rec = records.adversarial(root / "evidence", AdversarialCampaign.read(out),
                              command=["cageverify", "evaluate", "adversarial", "pol/ddpg_sc/seed0/policy"])
    reload(root, rec, root / "evidence")
    assert rec.id == "EV-adversarial" and rec.kind is Kind.EVALUATE_ADVERSARIAL
    n = sum(rows[0]["collisions"])
    assert rec.figures["collisions"] == n and rec.verdict is (Verdict.FAIL if n else Verdict.PASS)
    assert [c.name for c in rec.checks] == ["ddpg_sc/seed0.low"]
    assert rec.about["policy.ddpg_sc/seed0"].path == "pol/ddpg_sc/seed0/policy/policy.pt"
    assert rec.about["policy.ddpg_sc/seed0.card"].path == "pol/ddpg_sc/seed0/policy/policy.json"
    assert "spec" not in rec.about  # cages disabled
    png = [a for a in rec.artefacts if a.path.endswith(".png")]
    assert [a.path for a in png] == ["campaigns/adv/adversarial_deep_low.png"]
    assert "deep models" in png[0].caption and "'low'" in png[0].caption
    assert ev.status(rec, root).state in (State.SUPPORTED, State.FAILED)
    (pol / "policy.pt").write_bytes((pol / "policy.pt").read_bytes() + b"\0")
    st = ev.status(rec, root)
    assert st.state is State.STALE and [c.role for c in st.changes] == ["policy.ddpg_sc/seed0"]
    with pytest.raises(InputError):  # the weights no longer load as the campaign's policy
        records.adversarial(root / "evidence", AdversarialCampaign.read(out), command=["cageverify"])
    shutil.rmtree(pol)  # another valid policy at the same path: not the one the campaign ran
    shutil.copytree(REPO / "training" / "runs" / "ddpg" / "seed0" / "policy", pol)
    with pytest.raises(InputError, match=r"policy 'ddpg_sc/seed0' changed since the campaign ran"):
        records.adversarial(root / "evidence", AdversarialCampaign.read(out), command=["cageverify"])


def test_an_ncap_campaign_is_recorded_with_a_table_per_policy(root: Path) -> None:
    from cageverify.campaign import ncap, policies

    spec = bundled(root)
    out = root / "campaigns" / "ncap"
    doc = ncap.evaluate([policies.parse("idm")], spec, out)
    rec = records.ncap(root / "evidence", NcapCampaign.read(out), spec=spec, command=["cageverify", "evaluate", "ncap", "idm"])
    reload(root, rec, root / "evidence")
    assert rec.id == "EV-ncap" and rec.kind is Kind.EVALUATE_NCAP
    on = sum(r["impact"] for r in doc["policies"]["idm"]["cage_on"])
    off = sum(r["impact"] for r in doc["policies"]["idm"]["cage_off"])
    assert rec.verdict is (Verdict.FAIL if on else Verdict.PASS)
    assert rec.figures == {"policies": 1, "cases": len(ncap.cases()), "impacts_cage_off": off,
                           "impacts_cage_on": on}
    assert [c.name for c in rec.checks] == ["idm.cage_on", "idm.cage_off"]
    (t,) = rec.tables
    assert t.rows[0][:3] == ("idm", len(ncap.cases()), off) and t.rows[0][4] == on
    assert rec.about["scenarios"].path == "cageverify/scenarios/ncap"
    assert {"spec", "code.sim", "code.campaign.ncap", "code.rules"} <= set(rec.about)
    assert {a.path for a in rec.artefacts} == {"campaigns/ncap/ncap.json", "campaigns/ncap/ncap.md",
                                               "campaigns/ncap/campaign.json"}
    # the verdict is about the cage on: the policy alone hitting a target fails only its own check
    hit = {**doc["policies"]["idm"]["cage_off"][0], "impact": True, "impact_speed_kmh": 12.5}
    alone = {**doc, "policies": {"idm": {"cage_off": [hit, *doc["policies"]["idm"]["cage_off"][1:]],
                                         "cage_on": doc["policies"]["idm"]["cage_on"]}}}
    rec = records.ncap(root / "evidence", NcapCampaign.of(alone, out / "ncap.json"), spec=spec, command=["cageverify"])
    assert rec.figures["impacts_cage_off"] == off + 1
    assert rec.verdict is (Verdict.FAIL if on else Verdict.PASS)
    c_off = rec.check("idm.cage_off")
    assert c_off is not None and c_off.verdict is Verdict.FAIL and f"{hit['case']} at 12.5 km/h" in c_off.detail
    caged = {**doc, "policies": {"idm": {"cage_off": doc["policies"]["idm"]["cage_off"],
                                         "cage_on": [hit, *doc["policies"]["idm"]["cage_on"][1:]]}}}
    assert records.ncap(root / "evidence", NcapCampaign.of(caged, out / "ncap.json"), spec=spec, command=["cageverify"]).verdict is Verdict.FAIL
    with pytest.raises(InputError, match="about a spec"):
        records.ncap(root / "evidence", NcapCampaign.read(out), spec="specs/clean.toml", command=["cageverify"])


# ------------------------------------------------------------------ rss, envelope


def test_rss_records_one_check_per_friction(root: Path) -> None:
    from cageverify.analysis import rss

    spec = bundled(root)
    sweep = rss.cage_vs_rss_sweep(spec, ["0.4", "1.0"])
    rec = records.rss(root / "evidence", sweep, spec=spec, command=["cageverify", "rss"])
    reload(root, rec, root / "evidence")
    assert rec.id == "EV-rss" and rec.kind is Kind.RSS
    assert [c.name for c in rec.checks] == ["mu=0.4", "mu=1"]
    assert rec.verdict is Verdict.from_exit_code(sweep.exit_code)
    for c, r in zip(rec.checks, sweep.checks, strict=True):
        assert c.verdict is {"proved": Verdict.PASS, "refuted": Verdict.FAIL}.get(r.verdict.value,
                                                                                  Verdict.INCONCLUSIVE)
        if r.verdict.value == "refuted":
            assert c.detail and all(f"{k}=" in c.detail for k in (r.counterexample or {}))
    assert rec.figures["refuted"] == sum(r.verdict.value == "refuted" for r in sweep.checks)
    assert {"spec", "code.analysis.rss", "code.rules"} <= set(rec.about)
    with pytest.raises(InputError, match="about a spec"):
        records.rss(root / "evidence", sweep, spec="specs/clean.toml", command=["cageverify", "rss"])


@pytest.mark.parametrize(("counts", "verdict"), [
    ({"proved": 4, "refuted": 0, "unknown": 0, "error": 0}, Verdict.PASS),
    ({"proved": 3, "refuted": 1, "unknown": 0, "error": 0}, Verdict.FAIL),
    ({"proved": 3, "refuted": 0, "unknown": 1, "error": 0}, Verdict.INCONCLUSIVE),
    ({"proved": 3, "refuted": 1, "unknown": 1, "errors": 0}, Verdict.FAIL),
    ({"proved": 3, "refuted": 1, "unknown": 0, "errors": 1}, Verdict.INCONCLUSIVE),
])
def test_envelope_verdict_from_the_cell_counts(root: Path, counts: dict[str, int], verdict: Verdict) -> None:
    (root / "env.json").write_text("{}")
    (root / "env.png").write_bytes(b"\x89PNG")
    rec = records.envelope(root / "evidence", "env.json", {**counts, "horizon_steps": 50}, spec=None,
                           command=["cageverify", "envelope"], images={"env.png": "the envelope"})
    assert rec.id == "EV-envelope" and rec.kind is Kind.ENVELOPE and rec.verdict is verdict
    assert rec.figures["horizon_steps"] == 50 and rec.figures["cells"] == sum(counts.values())
    assert rec.figures["errors"] == counts.get("error", counts.get("errors"))
    assert [(a.path, a.caption) for a in rec.artefacts] == [("env.json", ""), ("env.png", "the envelope")]
    assert {"code.analysis.envelope", "code.analysis.bmc", "code.analysis.step_graph", "spec"} <= set(rec.about)


def test_envelope_cites_the_counterexamples_and_the_standstill_query_beside_its_result(root: Path) -> None:
    out = root / "env"
    (out / "counterexamples" / "cell0001").mkdir(parents=True)
    (out / "counterexamples" / "cell0001" / "scenario.toml").write_text("x = 1\n")
    (out / "envelope.json").write_text("{}")
    (out / "standstill.json").write_text("[]")
    rec = records.envelope(root / "evidence", out / "envelope.json", {"refuted": 1}, spec=None,
                           command=["cageverify", "envelope"])
    assert [a.path for a in rec.artefacts] == ["env/envelope.json", "env/standstill.json", "env/counterexamples"]


def test_envelope_checks_and_bad_summaries(root: Path) -> None:
    (root / "env.json").write_text("{}")
    rec = records.envelope(root / "evidence", root / "env.json",
                           {"proved": 1, "refuted": 1, "checks": [
                               {"name": "v=20,th=1.5", "verdict": "refuted", "detail": "gap=0 at step 9"},
                               {"name": "v=20,th=2", "verdict": "pass"}]},
                           spec=None, command=["cageverify", "envelope"])
    assert [(c.name, c.verdict, c.detail) for c in rec.checks] == [
        ("v=20,th=1.5", Verdict.FAIL, "gap=0 at step 9"), ("v=20,th=2", Verdict.PASS, "")]
    with pytest.raises(InputError, match=r"summary.refuted: must be a count"):
        records.envelope(root / "evidence", "env.json", {"proved": 1, "refuted": -1}, spec=None,
                         command=["cageverify"])
    with pytest.raises(InputError, match=r"summary.checks\[0\].verdict"):
        records.envelope(root / "evidence", "env.json", {"checks": [{"name": "x", "verdict": "meh"}]},
                         spec=None, command=["cageverify"])
    with pytest.raises(InputError, match=r"gone.json: artefacts: does not exist"):
        records.envelope(root / "evidence", "gone.json", {}, spec=None, command=["cageverify"])


def test_repair_records_the_repaired_specs_proof_and_goes_stale_with_its_spec(root: Path) -> None:
    from cageverify.analysis import repair

    spec = bundled(root)
    res = repair.repair(spec, out=root / "repaired.toml")
    rec = records.repair(root / "evidence", res, spec=spec, command=["cageverify", "repair", "-o", "repaired.toml"])
    reload(root, rec, root / "evidence")
    assert rec.id == "EV-repair-kuutti2021" and rec.kind is Kind.REPAIR and rec.verdict is Verdict.PASS
    assert len(rec.checks) == 15 and all(c.verdict is Verdict.PASS for c in rec.checks)
    assert rec.figures["TH.max_extra_brake"] == pytest.approx(0.2) and rec.figures["TTC.changed"] is False
    assert [a.path for a in rec.artefacts] == ["repaired.toml"]
    assert ev.status(rec, root).state is ev.State.SUPPORTED
    (root / "repaired.toml").write_text((root / "repaired.toml").read_text() + "# edited\n")
    st = ev.status(rec, root)
    assert st.state is ev.State.STALE and any("repaired.toml" in r for r in st.reasons)


# ------------------------------------------------------------------ what every record shares


def test_budgets_and_reproducibility_are_recorded_as_given(root: Path) -> None:
    rec = records.write_record(root / "evidence", id="EV-envelope", kind=Kind.ENVELOPE, command=["cageverify"],
                               verdict=Verdict.INCONCLUSIVE, title="t", about={},
                               budgets={"z3_rlimit": 250000, "paving_boxes": 2000}, reproducible=False)
    back = reload(root, rec, root / "evidence")
    assert back.budgets == {"z3_rlimit": 250000, "paving_boxes": 2000} and back.reproducible is False
    plain = records.write_record(root / "ev2", id="EV-x", kind=Kind.TESTS, command=["cageverify"],
                                 verdict=Verdict.PASS, title="t", about={})
    assert plain.budgets == {} and plain.reproducible is True


def _git(root: Path, *args: str) -> None:
    import os
    import subprocess

    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t", "GIT_CONFIG_NOSYSTEM": "1", "HOME": str(root)}
    subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True, env=env)


def test_an_evidence_run_started_on_a_clean_commit_stays_clean(root: Path) -> None:
    """make evidence rewrites the evidence folder and earlier records' artefacts (tracked files):
    neither makes a later record dirty; an edit of anything else does."""
    (root / "out").mkdir()
    (root / "out" / "ledger.json").write_text('{"v": 1}\n')
    (root / "evidence").mkdir()
    _git(root, "init", "-q")
    _git(root, "add", "-A")
    _git(root, "commit", "-q", "-m", "clean")
    first = records.write_record(root / "evidence", id="EV-a", kind=Kind.PROVE, command=["cageverify", "prove"],
                                 verdict=Verdict.PASS, title="a", about={}, artefacts=["out/ledger.json"])
    assert first.run.code.dirty is False and first.run.code.date is not None
    _git(root, "add", "-A")
    _git(root, "commit", "-q", "-m", "the first record")
    (root / "out" / "ledger.json").write_text('{"v": 2}\n')  # an earlier record's artefact, rewritten
    ev.write_to(root / "evidence", ev.make(id="EV-a", kind="prove", command=["cageverify"], verdict="pass",
                                           root=root, artefacts=["out/ledger.json"], packages=()))
    later = records.write_record(root / "evidence", id="EV-b", kind=Kind.TESTS, command=["cageverify"],
                                 verdict=Verdict.PASS, title="b", about={})
    assert later.run.code.dirty is False
    (root / "specs" / "clean.toml").write_text("# edited\n")  # a tracked input, not an output
    edited = records.write_record(root / "evidence", id="EV-c", kind=Kind.TESTS, command=["cageverify"],
                                  verdict=Verdict.PASS, title="c", about={})
    assert edited.run.code.dirty is True


def test_the_commands_with_work_budgets_pass_them_into_their_record(root: Path) -> None:
    spec = specmod.load("specs/clean.toml")
    rep = prover.prove(spec)
    rec = records.prove(root / "evidence", rep, spec, command=["cageverify", "prove"],
                        budgets={"z3_rlimit": 1000000}, reproducible=False)
    back = reload(root, rec, root / "evidence")
    assert back.budgets == {"z3_rlimit": 1000000} and back.reproducible is False
    (root / "env.json").write_text("{}")
    env = records.envelope(root / "evidence", "env.json", {"refuted": 1}, spec=None, command=["cageverify"],
                           budgets={"paving_budget": 2000})
    assert env.budgets == {"paving_budget": 2000} and env.reproducible is True


def test_cageverify_audit_digests_writes_the_list_the_record_cites(root: Path) -> None:
    from typer.testing import CliRunner

    from cageverify.cli import app

    rel = _trace(root).relative_to(root).as_posix()
    res = CliRunner().invoke(app, ["audit", rel, "--digests", "campaigns/x/audit.json"])
    assert res.exit_code == 2 and res.stderr.strip() == (
        "error: campaigns/x/audit.json: --digests: only with --evidence (the digest list is what the record cites)")
    res = CliRunner().invoke(app, ["audit", rel, "--digests", "campaigns/x/audit.json", "--evidence", "evidence"])
    assert res.exit_code == 0, res.output
    rec = ev.load(root / "evidence" / "EV-audit.json")
    assert [(a.path, a.lists) for a in rec.artefacts] == [("campaigns/x/audit.json", True)]
    assert ev.read_digests(root / "campaigns" / "x" / "audit.json") == [(rel, ev.sha256_file(root / rel))]
