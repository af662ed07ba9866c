"""The command line: verdicts and exit codes, clear errors without tracebacks."""

import os

from typer.testing import CliRunner

from gebc.cli import app

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
REORDERED = os.path.join(EXAMPLES, "paper-gains-reordered.toml")
runner = CliRunner()


def test_verify_verified_and_refuted(tmp_path):
    ok = runner.invoke(app, ["verify", REORDERED, "--theta", "0", "0.05", "--omega", "0", "1.5", "--certificate", str(tmp_path / "c.json")])
    assert ok.exit_code == 0, ok.output
    assert ok.output.count("Verified") == 2 and (tmp_path / "c-K1.json").exists()
    checked = runner.invoke(app, ["check-certificate", str(tmp_path / "c-K1.json")])
    assert checked.exit_code == 0 and "certificate OK" in checked.output, checked.output
    bad = runner.invoke(app, ["verify", REORDERED, "--theta", "0", "0.05", "--omega", "0", "2.5", "--controller", "K2"])
    assert bad.exit_code == 1, bad.output
    assert "Refuted" in bad.output and "witness" in bad.output


def test_errors_are_clear(tmp_path):
    r = runner.invoke(app, ["verify", REORDERED, "--theta", "0", "3.5", "--omega", "0", "1"])
    assert r.exit_code == 2 and "region.theta" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["verify", REORDERED, "--theta", "0", "0.1", "--omega", "0", "1", "--controller", "K7"])
    assert r.exit_code == 2 and "K7" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text(open(REORDERED).read().replace("lambda2 = 12.0", "lambda2 = 12.0\nspeed = 3"))
    r = runner.invoke(app, ["envelope", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "barrier.speed" in r.output and str(bad) in r.output


def test_envelope_and_plot(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text(open(REORDERED).read().replace("slices = 40", "slices = 3"))
    r = runner.invoke(app, ["envelope", str(scenario), "--out", str(tmp_path / "o"), "--delta", "0.01", "--no-progress"])
    assert r.exit_code == 0, r.output
    for f in ("envelope.json", "envelope.csv", "envelope.png", "envelope.svg"):
        assert (tmp_path / "o" / f).exists()
    r = runner.invoke(app, ["plot", str(tmp_path / "o" / "envelope.json"), "--out", str(tmp_path / "again")])
    assert r.exit_code == 0 and (tmp_path / "again.png").exists()


def test_envelope_full_brackets(tmp_path):
    import json

    scenario = tmp_path / "s.toml"
    scenario.write_text(open(REORDERED).read().replace("slices = 40", "slices = 2\ntheta_max = 0.5").replace("delta = 1e-3", "delta = 0.01"))
    runs = {}
    for name, flags in (("early", []), ("full", ["--full-brackets"])):
        r = runner.invoke(app, ["envelope", str(scenario), "--out", str(tmp_path / name), "--no-plot", "--no-progress", "--jobs", "1", *flags])
        assert r.exit_code == 0, r.output
        runs[name] = json.loads((tmp_path / name / "envelope.json").read_text())
    assert runs["early"]["settings"]["clip_early"] is True and runs["full"]["settings"]["clip_early"] is False
    limits = {k: [s["limit"] for c in v["controllers"] for s in c["slices"]] for k, v in runs.items()}
    assert "clip" in limits["early"] and "clip" not in limits["full"]
    values = {k: [s["value"] for c in v["controllers"] for s in c["slices"]] for k, v in runs.items()}
    assert all(abs(a - b) <= 0.01 + 1e-12 for a, b in zip(values["early"], values["full"]))
    # a directory of clip slices is not continued as full brackets
    r = runner.invoke(app, ["envelope", str(scenario), "--out", str(tmp_path / "early"), "--no-plot", "--no-progress", "--full-brackets"])
    assert r.exit_code == 2 and "different scenario" in r.output


def test_algorithm1_dumps_every_query(tmp_path):
    scenario = tmp_path / "s.toml"
    text = open(REORDERED).read().replace("slices = 40", "slices = 1\ntheta_max = 0.05").replace('name = "direct"', 'name = "paper"').replace("delta = 1e-3", "delta = 0.5")
    scenario.write_text(text)
    dump = tmp_path / "queries"
    r = runner.invoke(app, ["envelope", str(scenario), "--out", str(tmp_path / "o"), "--dump-queries", str(dump), "--no-plot", "--no-progress", "--jobs", "1"])
    assert r.exit_code == 0, r.output
    files = sorted(dump.glob("*.smt2"))
    result = __import__("json").loads((tmp_path / "o" / "envelope.json").read_text())
    assert len(files) == sum(s["queries"] for c in result["controllers"] for s in c["slices"]) > 0
    assert all("(check-sat)" in f.read_text() for f in files)
