"""The real drives judged at a stated sensitivity (docs/identification.md, "Judged at a stated
sensitivity"; the model uncertainty of forensic/model_uncertainty.py).

Per real drive (NGSIM I-80 lanes 1-4, the OpenACC platoon) and split (``first``: fit on the
first 60 %, replay the last 40 %; ``last``: the other way round), ``forensic identify`` on the
fit segment (the CLI's defaults: the model uncertainty stated as the 95 % upper bound), then
``forensic replay`` (control-residual, the default variant) of the disjoint segment with
three model files:

- ``none``: the law without a stated model uncertainty (the fit-error rule of last session);
- ``estimate``: the model uncertainty at its point estimate;
- ``bound``: the default (its 95 % upper bound).

For each: followers flagged, not evaluated (by code), judged, and each follower's smallest
detectable deviation ``X``. Then, with the default model file and the judgement's bound lifted
(so that the detector's own result at ``X`` shows whatever the bound would say), attacks
spliced 30 % into the replayed segment, and not before 7.9 s (the detector's first test
less its baseline's 3 s guard; bench/splicing.py, ``effect``): a control deviation
(``bias``) of ``m X`` for each ``--multiples`` ``m`` on every follower, the urban law (V2I) on
every follower, and a V2V FDI of ``2 X / ff_u`` and a replay of the messages 5 s old on every
follower whose law reads ``u_p``. Detected: flagged at or after the onset, on a follower the
nominal replay does not flag; the delay; isolated as V2I.

``--led-grades clean,mid`` adds the platoons led by the real UDDS and HWFET drives with known
laws (bench/real_drives.py; 600 s, the ``first`` split only): the same protocol where the fit
data are long enough to state a small model uncertainty.

Run: ``python bench/real_drives_sensitivity.py [--data ../shared/data] [--only NAME,...]
[--multiples 0.5,1,2,4] [--led-grades clean,mid] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from real_drives import cut, ingest, with_mode
from splicing import splice
from typer.testing import CliRunner

# bench/ingest.py would shadow the project's ``ingest`` package, which the CLI (run here in
# process) imports: the siblings are imported, so bench/ leaves the path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.modules.pop("ingest", None)

from forensic.cli.app import app  # noqa: E402
from forensic.errors import TraceFormatError  # noqa: E402
from forensic.model import load_model_file  # noqa: E402
from forensic.trace import Trace, write_trace  # noqa: E402

runner = CliRunner()
UNBOUNDED = 1e9
#: When control-residual makes its first test in a segment, s (settling 3 s, the baseline's
#: 5 s warm-up and its 3 s guard; measured 10.9 s, docs/identification.md).
FIRST_TEST_S = 10.9
GUARD_S = 3.0


def _cli(*args: str) -> None:
    res = runner.invoke(app, list(args))
    if res.exit_code not in (0, 1, 2) or "Error" in (res.output or "")[:20]:
        raise RuntimeError(f"forensic {' '.join(args[:1])}: exit {res.exit_code}: {res.output[-300:]}")


def _variants_of(model_file: Path, folder: Path) -> dict[str, Path]:
    """The three model files: without, at the point estimate, at the bound (as written), and
    the bound with the judgement's bound lifted (for the splices)."""
    doc = json.loads(model_file.read_text())
    out = {"bound": model_file}
    none = json.loads(json.dumps(doc))
    for f in none["followers"].values():
        f.pop("model_error", None)
    none["judgement"].pop("max_smallest_detectable_mps2", None)
    est = json.loads(json.dumps(doc))
    for i, f in est["followers"].items():
        if "model_error" in f:
            f["model_error"]["std_mps2"] = doc["identification"]["followers"][i]["fit"]["equation_error"]["estimate_mps2"]
    lifted = json.loads(json.dumps(doc))
    lifted["judgement"]["max_smallest_detectable_mps2"] = UNBOUNDED
    for name, d in (("none", none), ("estimate", est), ("lifted", lifted)):
        out[name] = folder / f"model-{name}.json"
        out[name].write_text(json.dumps(d))
    return out


def _replay(trace: Trace, model_file: Path, folder: Path) -> dict:
    src, out = folder / "replayed.parquet", folder / "findings.json"
    write_trace(trace, src)
    out.unlink(missing_ok=True)
    runner.invoke(app, ["replay", str(src), "--out", str(out), "--model", str(model_file)])
    if not out.is_file():
        return {"error": "no findings"}
    d = json.loads(out.read_text())
    per = {}
    for v in d["vehicles"][1:]:
        noise = v.get("noise")
        x = min(m["threshold_mps2"] for f in noise["filters"] for m in f["modes"].values()) if noise else None
        per[str(v["index"])] = {"verdict": v["verdict"], "detected_s": v["v2x_detected_s"],
                                "isolated_s": v["v2i_isolated_s"], "smallest_detectable_mps2": x,
                                "code": (v.get("not_evaluated") or {}).get("code"),
                                "detector_flagged_s": (v.get("not_evaluated") or {}).get("detector_flagged_s")}
    s = d["summary"]
    return {"flagged": s["v2x_detected"], "isolated": s["v2i_isolated"], "not_evaluated": s.get("not_evaluated", []),
            "verdict": s["verdict"], "followers": per}


def _outcome(res: dict, nominal: dict, j: int, onset: float) -> dict:
    f = res.get("followers", {}).get(str(j), {})
    det = f.get("detected_s")
    quiet = nominal["followers"][str(j)]["detected_s"] is None
    return {"detected": det is not None and det >= onset and quiet, "delay_s": None if det is None else round(det - onset, 2),
            "before_onset": det is not None and det < onset, "flagged_in_nominal": not quiet,
            "isolated": j in res.get("isolated", []), "no_test": f.get("code") == "no_test"}


def study(data: Path, only: tuple[str, ...], multiples: tuple[float, ...], grades: tuple[str, ...] = ()) -> dict:
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name, trace in ingest(data, folder, grades).items():
            if only and not any(o in name for o in only):
                continue
            trace, dur = with_mode(trace), trace.duration_s
            for split in ("first",) if "simulated" in name else ("first", "last"):
                fit_w, test_w = ((0.0, 0.6 * dur), (0.6 * dur, dur)) if split == "first" else ((0.4 * dur, dur), (0.0, 0.4 * dur))
                write_trace(cut(trace, *fit_w), folder / "fit.parquet")
                model_file = folder / "model.json"
                started = time.perf_counter()
                _cli("identify", str(folder / "fit.parquet"), "--out", str(model_file))
                files = _variants_of(model_file, folder)
                model, _ = load_model_file(model_file)
                doc = json.loads(model_file.read_text())
                test = cut(trace, *test_w)
                res: dict = {"fit_s": [round(w, 1) for w in fit_w], "test_s": [round(w, 1) for w in test_w],
                             "identify_s": round(time.perf_counter() - started, 1),
                             "laws": {i: {"structure": r["structure"], "fit_error_mps2": r["fit"].get("free_run_std", r["fit"]["residual_std"])["accel_mps2"],
                                          "one_step_error_mps2": r["fit"]["residual_std"]["accel_mps2"],
                                          **{k: r["fit"].get("equation_error", {}).get(k) for k in (
                                              "estimate_mps2", "std_mps2", "lag1", "effective_samples", "total_std_mps2",
                                              "noise_std_mps2")}}
                                      for i, r in doc["identification"]["followers"].items()},
                             "replay": {k: _replay(test, files[k], folder) for k in ("none", "estimate", "bound", "lifted")}}
                nominal = res["replay"]["lifted"]
                # The test subtracts a baseline lagged by its 3 s guard: an attack from 3 s before
                # the first test is not in it when testing starts; one that starts earlier is
                # learnt by it (measured: a step from 3.9 s into a 13 s segment is not seen).
                span = test_w[1] - test_w[0]
                onset = max(0.3 * span, FIRST_TEST_S - GUARD_S)
                t_a = test_w[0] + onset
                attacks: dict = {}
                n = trace.n_vehicles - 1
                for j in range(1, n + 1):
                    x = nominal["followers"][str(j)]["smallest_detectable_mps2"]
                    if x is None:
                        continue
                    ff_u = model.for_follower(j).mode(1).ff_u
                    plan = [("bias", m * x, f"bias {m:g}X") for m in multiples] + [("v2i", 0.0, "v2i")]
                    if ff_u != 0.0:
                        plan += [("v2v", 2.0 * x / ff_u, "v2v FDI 2X"), ("replay", 5.0, "replay 5 s")]
                    rows = {}
                    for kind, mag, label in plan:
                        spliced = cut(splice(trace, model, j, t_a, kind, "effect", magnitude=mag), *test_w)
                        try:
                            outcome = _outcome(_replay(spliced, files["lifted"], folder), nominal, j, onset)
                        except TraceFormatError as err:  # e.g. speeds above 100 m/s: no such attack is driven
                            outcome = {"implausible": str(err).split(": ", 1)[-1][:120]}
                        rows[label] = {"magnitude": round(mag, 4), **outcome}
                    attacks[str(j)] = {"smallest_detectable_mps2": x,
                                       "judged_at_default_bound": res["replay"]["bound"]["followers"][str(j)]["code"] is None,
                                       "attacks": rows}
                res["attacks"] = attacks
                res["onset_s"] = round(onset, 2)
                out.setdefault(name, {})[split] = res
                _print(name, split, res, multiples)
    return out


def _print(name: str, split: str, res: dict, multiples: tuple[float, ...]) -> None:
    print(f"{name} {split}: fit {res['fit_s']} s, replay {res['test_s']} s (identified in {res['identify_s']} s)", flush=True)
    for i, law in res["laws"].items():
        print(f"  {i}: {law['structure']} E {law['fit_error_mps2']:.2f}; equation error beyond noise "
              f"{law['estimate_mps2']} (bound {law['std_mps2']}, lag1 {law['lag1']}, n_eff {law['effective_samples']})", flush=True)
    for k in ("none", "estimate", "bound"):
        r = res["replay"][k]
        if "error" in r:
            print(f"  replay {k}: {r['error']}", flush=True)
            continue
        codes: dict[str, int] = {}
        for f in r["followers"].values():
            if f["code"]:
                codes[f["code"]] = codes.get(f["code"], 0) + 1
        xs = [f["smallest_detectable_mps2"] for f in r["followers"].values() if f["smallest_detectable_mps2"]]
        print(f"  replay ({k}): flagged {r['flagged']} not evaluated {r['not_evaluated']} {codes}; X "
              + (f"{min(xs):.2f}-{max(xs):.2f}" if xs else "-"), flush=True)
    for j, a in res["attacks"].items():
        cells = "; ".join(_cell(lab, o) for lab, o in a["attacks"].items())
        print(f"  splice on {j} (X {a['smallest_detectable_mps2']:.2f}, judged at the bound "
              f"{a['judged_at_default_bound']}): {cells}", flush=True)


def _cell(label: str, o: dict) -> str:
    """D: detected (with its delay), n: flagged in the nominal replay too, -: missed."""
    if "implausible" in o:
        return f"{label} implausible"
    mark = "D" if o["detected"] else "n" if o["flagged_in_nominal"] else "-"
    delay = "" if o["delay_s"] is None else f" {o['delay_s']}s"
    return f"{label} {mark}{delay}{' iso' if o['isolated'] else ''}"


def summarise(result: dict, multiples: tuple[float, ...]) -> dict:
    """Counts over every segment: nominal flags per model file, and per attack the
    detection rate (over followers not flagged in the nominal replay), delays, isolation."""
    out: dict = {"replay": {}, "attacks": {}}
    for k in ("none", "estimate", "bound"):
        flagged = judged = total = 0
        codes: dict[str, int] = {}
        for splits in result.values():
            for res in splits.values():
                r = res["replay"][k]
                for f in r.get("followers", {}).values():
                    total += 1
                    if f["code"]:
                        codes[f["code"]] = codes.get(f["code"], 0) + 1
                    else:
                        judged += 1
                        flagged += f["detected_s"] is not None
        out["replay"][k] = {"followers": total, "judged": judged, "flagged": flagged, "not_evaluated": codes}
    for splits in result.values():
        for res in splits.values():
            for a in res["attacks"].values():
                for lab, o in a["attacks"].items():
                    for scope in ("all", "judged at the bound"):
                        if scope != "all" and not a["judged_at_default_bound"]:
                            continue
                        row = out["attacks"].setdefault(scope, {}).setdefault(lab, {
                            "spliced": 0, "testable": 0, "detected": 0, "delays_s": [], "isolated": 0})
                        row["spliced"] += 1
                        if "implausible" in o or o["flagged_in_nominal"] or o["no_test"]:
                            continue
                        row["testable"] += 1
                        row["detected"] += o["detected"]
                        row["isolated"] += o["detected"] and o["isolated"]
                        if o["detected"]:
                            row["delays_s"].append(o["delay_s"])
    for scope in out["attacks"].values():
        for row in scope.values():
            d = row.pop("delays_s")
            row["delay_s"] = [min(d), float(np.median(d)), max(d)] if d else None
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--only", default="", help="only the logs whose name contains one of these (comma-separated)")
    parser.add_argument("--multiples", default="0.5,1,2,4", help="control deviations spliced, in units of X")
    parser.add_argument("--led-grades", default="", help="also the UDDS/HWFET-led simulated platoons with known laws "
                        "(bench/real_drives.py) at these impairment grades, e.g. clean,mid")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    multiples = tuple(float(m) for m in args.multiples.split(","))
    result = study(args.data, tuple(x for x in args.only.split(",") if x), multiples,
                   tuple(g for g in args.led_grades.split(",") if g))
    summary = summarise(result, multiples)
    print(json.dumps(summary, indent=1), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"real": result, "summary": summary}, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
