"""Oracle study: what the exact geometry gives the keypoint and complementary depths under measured input errors.

    .venv/bin/python benchmarks/oracle.py [--cars 60000] [--size 416x128] [--markdown docs/results/oracle.md]

For each scene profile (``kitti``, ``stress``) and each error setting, KITTI-like cars are drawn with their
exact centre keypoints (:mod:`monocd.eval.oracle`), the input errors are injected, and per drop-below-camera
bin the keypoint (Eq. 13) and complementary (Eq. 14) depths are scored: MAE, ESOP (share of cars whose two
errors have opposite signs), their error correlation, and the gain of merging them (Eq. 2 with oracle sigmas,
and the minimum-variance merge) over the keypoint depth alone.

The "measured" error sizes are those of the trained MonoCD (paper) models of ``docs/results/complementary.json``
(``--measured``; the mean over its seeds of the centre keypoints' common-mode and differential row MAE, the 3D
height MAE and the y_glo MAE, at the benchmark's 416x128 images), turned into normal standard deviations
(sd = MAE * sqrt(pi / 2)). A small grid around them: each source alone, y exact, all x0.5 and x2. Prints one
JSON object; writes a Markdown summary when ``--markdown`` is given.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from machine import machine_info  # noqa: E402  (benchmarks/machine.py)

from monocd.eval.oracle import InputErrors, run_oracle, sample_cars, summarize  # noqa: E402

MAE_TO_SD = math.sqrt(math.pi / 2)  # a zero-mean normal's sd from its mean absolute value
MODEL = "MonoCD (paper)"


def measured_errors(path: Path) -> tuple[InputErrors, dict]:
    """The MonoCD (paper) models' input errors of ``docs/results/complementary.json``, MAE averaged over seeds."""
    data = json.loads(path.read_text())
    runs = [r["diagnostics"]["error_sources"] for r in data["models"][MODEL]]

    def mean(get) -> float:
        return sum(get(r) for r in runs) / len(runs)

    mae = {"row_common_px": mean(lambda r: r["rows_px"]["common"]["mae"]),
           "row_diff_px": mean(lambda r: r["rows_px"]["diff"]["mae"]),
           "height_m": mean(lambda r: r["height"]["mae"]), "y_glo_m": mean(lambda r: r["y"]["mae"])}
    return InputErrors(**{k: v * MAE_TO_SD for k, v in mae.items()}), {"model": MODEL, "seeds": len(runs), "mae": mae,
                                                                        "image_size": data["dataset"]["size"]}


def settings(measured: InputErrors) -> dict[str, InputErrors]:
    grid = {"measured": measured, "none (kitti: label offsets only)": InputErrors()}
    for name in ("height_m", "y_glo_m", "row_common_px", "row_diff_px"):
        grid[f"{name} only"] = measured.only(name)
    grid["measured, y exact"] = InputErrors(measured.row_common_px, measured.row_diff_px, measured.height_m, 0.0)
    grid["measured x0.5"] = measured.scaled(0.5)
    grid["measured x2"] = measured.scaled(2.0)
    return grid


def run(cars_n: int, size: tuple[int, int], measured: InputErrors, seed: int) -> dict:
    out: dict = {}
    for profile in ("kitti", "stress"):
        cars = sample_cars(cars_n, profile=profile, size=size, seed=seed)
        out[profile] = {"cars": len(cars.depth), "settings": {}}
        for j, (name, errors) in enumerate(settings(measured).items()):
            result = run_oracle(cars, errors, seed=seed * 100 + j)
            out[profile]["settings"][name] = {"errors_sd": errors.__dict__, **summarize(result)}
        on_plane = sample_cars(cars_n, profile=profile, size=size, seed=seed, jitter=False)
        h_only = measured.only("height_m")
        out[profile]["settings"]["height_m only, no label offsets"] = {
            "errors_sd": h_only.__dict__, **summarize(run_oracle(on_plane, h_only, seed=seed))}
        exact = summarize(run_oracle(on_plane, InputErrors(), seed=seed))["all"]
        out[profile]["all_true_max_abs_error_m"] = max(exact["mae_key_m"], exact["mae_comp_m"])
    return out


def _f(v, digits: int = 1) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def markdown(result: dict, command: str) -> str:
    m = result["measured"]
    L = ["# Oracle study: the keypoint and complementary depths under measured input errors", "",
         f"Command: `{command}` ({result['seconds']:.1f} s)  ",
         f"Machine: {result['machine']}", "",
         "Exact geometry of KITTI-like cars (`monocd.eval.oracle`: the synthetic generator's road planes, depth "
         "histogram and label offsets per profile; KITTI car sizes; one nominal KITTI camera scaled to "
         f"{result['size'][0]}x{result['size'][1]}; KITTI's 25 px height filter, scaled), with independent "
         "zero-mean normal errors injected on the centre keypoints' rows (common-mode and differential), the 3D "
         "height H and y_glo. Eq. 13 / Eq. 14 as in `monocd.geometry`. Oracle sigmas: each depth's true sd "
         "under the error model (linearised). Merge: Eq. 2 (1/sigma weights) with the oracle sigmas; "
         "best: the minimum-variance linear merge, which also knows the two errors' covariance. Gain: % of the "
         "keypoint depth's MAE removed by the merge. ESOP: % of cars whose two errors have opposite signs.", "",
         f"Measured error sizes: the {m['model']} models of `docs/results/complementary.json` ({m['seeds']} seeds, "
         f"{m['image_size'][0]}x{m['image_size'][1]} images, see `docs/results/complementary.md`): MAE of the common-mode "
         f"row error {m['mae']['row_common_px']:.2f} px, differential (segment length) "
         f"{m['mae']['row_diff_px']:.2f} px, H {m['mae']['height_m']:.3f} m, y_glo {m['mae']['y_glo_m']:.3f} m; "
         "as normal sds (x sqrt(pi/2)): " + ", ".join(f"{k} {v:.3f}" for k, v in result["measured_sd"].items())
         + ".", "",
         "All inputs true (and no label offsets): largest error " + ", ".join(
             f"{p} {result['profiles'][p]['all_true_max_abs_error_m']:.1e} m" for p in ("kitti", "stress"))
         + " (the geometry path is exact).", ""]
    for profile, res in result["profiles"].items():
        L += [f"## Profile `{profile}` ({res['cars']} cars)", "",
              "| errors | cars (%) by drop N = y - H/2 (m) | MAE key / comp (m) | ESOP (%) | corr | "
              "gain Eq. 2 (%) | gain best (%) |", "|---|---|---|---|---|---|---|"]
        for name, s in res["settings"].items():
            a = s["all"]
            L.append(f"| {name} | all | {_f(a['mae_key_m'], 2)} / {_f(a['mae_comp_m'], 2)} | {_f(a['esop_pct'])} | "
                     f"{_f(a['corr'], 2)} | {_f(a['gain_merge_pct'])} | {_f(a['gain_best_pct'])} |")
            for label, b in s["by_drop"].items():
                if not b["cars"]:
                    continue
                L.append(f"| | {label}: {b['share_pct']:.1f} | {_f(b['mae_key_m'], 2)} / {_f(b['mae_comp_m'], 2)} | "
                         f"{_f(b['esop_pct'])} | {_f(b['corr'], 2)} | {_f(b['gain_merge_pct'])} | "
                         f"{_f(b['gain_best_pct'])} |")
        L.append("")
    L += ["## Reading", "", READING, ""]
    return "\n".join(L)


READING = """\
See the module docstring of `monocd/eval/oracle.py` for the first-order algebra behind these rules.
- **H errors alone, cars exactly on the plane** ("height_m only, no label offsets", and "height_m only" in
  `stress`) give opposite signs for every car whose centre lies below the camera (ESOP 100 % in every bin
  with N > 0.3 m, 0 % above the camera), and Eq. 2 with oracle sigmas then cancels the error exactly (gain
  100 % in those bins): the paper's mechanism in its pure form. Over all cars the share above the camera
  decides how much of it survives: about 16 % of the cars in `stress`, under 1 % in `kitti`. In `kitti` the
  label offsets (a y error Eq. 14 cannot avoid) lower it to 76-88 % ESOP and ~68 % gain. The "best" merge
  may weight a branch negatively, so it also cancels same-sign errors (N < 0); Eq. 2 cannot.
- **y_glo and common-mode row errors** move only Eq. 14; the differential row error moves Eq. 13 and, through
  y_glo read off the tilted plane at the moved bottom row, also Eq. 14 (0.3-1.5 m MAE in the N > 0.3 m
  bins of `stress` at 416x128; its sign there depends on the pitch, hence on N). Independent errors pull ESOP towards 50 % and the
  correlation towards 0, and Eq. 14's error grows as z / N: where the centre is less than 0.3 m below the camera Eq. 14 is useless (errors of tens
  of metres) and the merge must give it no weight.
- **With the measured error sizes** the complementary depth still helps an oracle-sigma merge wherever
  N > 0.3 m. Over all cars Eq. 2 with oracle sigmas removes about a third of the keypoint depth's MAE (the
  "measured" rows, "all": 36 % on `kitti`, 31 % on `stress`, where a quarter of the cars have N < 0.3 m and
  there the merge loses, their Eq. 14 errors of tens of metres leaking into it). This is the yardstick for a
  trained model's 7-vs-4 branch gain (`docs/results/complementary.md`, "Inside each model"). Near and above N = 0
  even the oracle merge loses: its linearised sigmas are wrong where Eq. 14 is far from linear.
- **Label offsets** (the `kitti` profile's N(0, 5 cm) bottoms off the plane) alone already give Eq. 14 about
  1.5 m MAE (the "none" rows of `kitti`; Eq. 13 stays exact): the floor of any y_glo read off a plane.
- The oracle assumes independent, normal, constant-size errors. The trained models' errors are none of these
  (their keypoint depth MAE is about 2.2 m on the `kitti` valtest set, far smaller than this oracle's with the
  measured pixel errors: their row errors are smaller on near cars and correlated): read the signs, the bins
  and the relative gains, not the absolute MAEs."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cars", type=int, default=60000, help="candidate cars per profile (before the filter)")
    ap.add_argument("--size", default="416x128", help="image size WxH (default: the benchmark's, where the "
                                                      "errors were measured)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--measured", type=Path, default=Path("docs/results/complementary.json"))
    ap.add_argument("--markdown", type=Path, default=None, help="write the summary here (e.g. docs/results/oracle.md)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    measured, source = measured_errors(args.measured)
    result = {"benchmark": "oracle", "cars": args.cars, "size": list(size), "seed": args.seed, "measured": source,
              "measured_sd": measured.__dict__,
              "profiles": run(args.cars, size, measured, args.seed)}
    result["seconds"] = round(time.perf_counter() - start, 2)
    result["machine"] = machine_info("cpu")
    if args.markdown is not None:
        command = "python benchmarks/oracle.py" + (f" --cars {args.cars}" if args.cars != 60000 else "") + (
            f" --size {args.size}" if args.size != "416x128" else "") + f" --markdown {args.markdown}"
        args.markdown.write_text(markdown(result, command) + "\n")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
