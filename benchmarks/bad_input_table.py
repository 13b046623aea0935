"""The README's "Bad input" table: every class of bad experiment input and the message `ilcrun run` gives for it.

Each case writes `exp.yaml` (the paper's arm, configs/two_link_literal.yaml on a 2 s horizon with dt 5 ms,
3 iterations, feedback scale -0.5) and `two_link.urdf` into a temporary folder, changes one thing, runs
`python -m ilcrun run exp.yaml -q -o out.h5 [--set ...]` there as a real process and records its exit code and
stderr. A case whose output is not exactly one line with exit code 2 is flagged in the table (and the script
exits 1), so the table doubles as a check.

    python benchmarks/bad_input_table.py            # print the markdown table
    python benchmarks/bad_input_table.py --readme   # and replace the table in README.md's "## Bad input" section
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
URDF = (ROOT / "robots" / "two_link.urdf").read_text()


def base_raw() -> dict:
    raw = yaml.safe_load((ROOT / "configs" / "two_link_literal.yaml").read_text())
    raw.update(horizon=2.0, dt=0.005, iterations=3)
    raw["reference"]["tf"] = 1.0
    raw["controller"]["feedback"]["scale"] = -0.5
    raw["disturbances"][0]["t"] = 1.5
    raw["robot"]["urdf"] = "two_link.urdf"
    return raw


def put(path: str, value):
    def f(raw):
        cur = raw
        parts = path.split(".")
        for p in parts[:-1]:
            cur = cur[int(p)] if isinstance(cur, list) else cur[p]
        cur[parts[-1]] = value
    return f


# (class, what is wrong as shown in the table, how: mut / text / urdf / args)
CASES = [
    ("YAML syntax", "bad indentation (`yf:` one space deeper than `tf:`)", dict(text=lambda t: t + "reference:\n  tf: 1\n   yf: 2\n")),
    ("YAML syntax", "a NUL byte in the file", dict(text=lambda t: "\x00")),
    ("YAML syntax", "the file is a list, not a mapping", dict(text=lambda t: "- 1\n- 2\n")),
    ("unknown key", "`controller.epsilonn: 0.5`", dict(mut=put("controller.epsilonn", 0.5))),
    ("unknown key", "`iteratons: 3` at the top", dict(mut=put("iteratons", 3))),
    ("missing field", "no `controller` section", dict(mut=lambda r: r.pop("controller"))),
    ("wrong type", "`iterations: many`", dict(mut=put("iterations", "many"))),
    ("wrong type", "`iterations: true`", dict(mut=put("iterations", True))),
    ("wrong type", "`controller.feedback: 3`", dict(mut=put("controller.feedback", 3))),
    ("wrong type", "`robot.actuated: 5`", dict(mut=put("robot.actuated", 5))),
    ("wrong type", "`reference.yf: [pi/]`", dict(mut=put("reference.yf", ["pi/"]))),
    ("wrong type", "`u0: abc` (allowed: `quasi_static` or numbers)", dict(mut=put("u0", "abc"))),
    ("not finite", "`q0: .nan`", dict(mut=put("q0", float("nan")))),
    ("out of range", "`controller.epsilon: 1.5`", dict(mut=put("controller.epsilon", 1.5))),
    ("out of range", "`robot.stiffness: [-0.5, 0.5]`", dict(mut=put("robot.stiffness", [-0.5, 0.5]))),
    ("out of range", "`robot.damping: -0.1`", dict(mut=put("robot.damping", -0.1))),
    ("out of range", "`dt: 0`", dict(mut=put("dt", 0))),
    ("out of range", "`dt: 0.003` with horizon 2", dict(mut=put("dt", 0.003))),
    ("out of range", "`horizon: 1e12`", dict(mut=put("horizon", 1e12))),
    ("out of range", "`reference.tf: 5` with horizon 2", dict(mut=put("reference.tf", 5.0))),
    ("out of range", "`disturbances.0.t: 5` with horizon 2", dict(mut=put("disturbances.0.t", 5.0))),
    ("out of range", "`controller.qfilter: {cutoff: 1000}` with dt 5 ms", dict(mut=put("controller.qfilter", {"cutoff": 1000}))),
    ("out of range", "`controller.qfilter: {cutoff: 2}` with horizon 0.03 s, dt 5 ms (7 samples per trial)",
     dict(mut=lambda r: (r.update(horizon=0.03), r["reference"].update(tf=0.02), r["disturbances"][0].update(t=0.01),
                         r["controller"].update(qfilter={"cutoff": 2})))),
    ("URDF", "`robot.urdf: nope.urdf` (no such file)", dict(mut=put("robot.urdf", "nope.urdf"))),
    ("URDF", "not well-formed XML", dict(urdf="<robot name='x'><link name='a'>")),
    ("URDF", "a joint names a missing parent link", dict(urdf=URDF.replace('<parent link="link1"/>', '<parent link="nolink"/>'))),
    ("URDF", "root element is not `<robot>`", dict(urdf="<foo/>")),
    ("URDF", "a `continuous` joint (nq = 2)", dict(urdf=URDF.replace('name="elbow" type="revolute"', 'name="elbow" type="continuous"'))),
    ("URDF", "no movable joints", dict(urdf="<robot name='x'><link name='a'/></robot>")),
    ("joint names", "`robot.actuated: [wrist]`", dict(mut=put("robot.actuated", ["wrist"]))),
    ("joint names", "`disturbances.0.joints: [wrist]`", dict(mut=put("disturbances.0.joints", ["wrist"]))),
    ("joint names", "`robot.actuated: [shoulder, shoulder]`", dict(mut=put("robot.actuated", ["shoulder", "shoulder"]))),
    ("actuated vs output", "`robot.actuated: [shoulder, elbow]` with a 1-row `output.C`",
     dict(mut=put("robot.actuated", ["shoulder", "elbow"]))),
    ("matrix shape", "`output.C: [[1, 1, 1]]` (2 joints)", dict(mut=put("output.C", [[1, 1, 1]]))),
    ("matrix shape", "`output.C: [[1], [1, 1]]` (ragged)", dict(mut=put("output.C", [[1], [1, 1]]))),
    ("matrix shape", "`output.C: [[0, 0]]` (rank 0)", dict(mut=put("output.C", [[0, 0]]))),
    ("matrix shape", "`controller.feedback.upsilon: [20, [1, 2], 1]` (m = 1)", dict(mut=put("controller.feedback.upsilon", [20, [1, 2], 1]))),
    ("matrix shape", "`controller.feedback.upsilon: [1, 2]` (r + 1 = 3 needed)", dict(mut=put("controller.feedback.upsilon", [1, 2]))),
    ("matrix shape", "`controller.feedforward.upsilon: [10, 1, 0]` (Ups_r singular)", dict(mut=put("controller.feedforward.upsilon", [10, 1, 0]))),
    ("list length", "`robot.stiffness: [0.5, 0.5, 0.5]` (2 joints)", dict(mut=put("robot.stiffness", [0.5, 0.5, 0.5]))),
    ("list length", "`robot.damping: [0.1, 0.1, 0.1]`", dict(mut=put("robot.damping", [0.1, 0.1, 0.1]))),
    ("list length", "`q0: [0, 0, 0]`", dict(mut=put("q0", [0, 0, 0]))),
    ("list length", "`disturbances.0.delta: [1, 2]` for one joint", dict(mut=put("disturbances.0.delta", [1, 2]))),
    ("law", "`--set controller.feedback.scale=-1` (I + scale Ups_r singular)", dict(args=["--set", "controller.feedback.scale=-1"])),
    ("--set", "`--set controller.gain=1` (no such field)", dict(args=["--set", "controller.gain=1"])),
    ("--set", "`--set robot.urdf.path=x` (inside a value)", dict(args=["--set", "robot.urdf.path=x"])),
    ("--set", "`--set controller.feedback.upsilon.7=5`", dict(args=["--set", "controller.feedback.upsilon.7=5"])),
    ("--set", "`--set controller.epsilon` (no `=`)", dict(args=["--set", "controller.epsilon"])),
    ("--set", "`--set controller.epsilon=2`", dict(args=["--set", "controller.epsilon=2"])),
    ("--set", "`--set robot.actuated=[wrist]`", dict(args=["--set", "robot.actuated=[wrist]"])),
    ("result file", "`-o exp.yaml` (exists, no `--force`)", dict(args=["-o", "exp.yaml"])),
    ("result file", "`-o exp.yaml/r.h5` (the folder is a file)", dict(args=["-o", "exp.yaml/r.h5"])),
]


def run_case(case) -> tuple[str, str, int, str, bool]:
    cls, what, how = case
    with tempfile.TemporaryDirectory(prefix="ilcrun-bad-") as d:
        d = Path(d)
        (d / "two_link.urdf").write_text(URDF)
        raw = base_raw()
        if "urdf" in how:
            (d / "bad.urdf").write_text(how["urdf"])
            raw["robot"]["urdf"] = "bad.urdf"
        if "mut" in how:
            how["mut"](raw)
        text = yaml.safe_dump(raw, sort_keys=False)
        (d / "exp.yaml").write_text(how["text"](text) if "text" in how else text)
        p = subprocess.run([sys.executable, "-m", "ilcrun", "run", "exp.yaml", "-q", "-o", "out.h5", *how.get("args", [])],
                           cwd=d, capture_output=True, text=True, timeout=300)
        err = p.stderr.strip().replace(str(d) + "/", "").replace(str(d), ".")
        ok = p.returncode == 2 and len(err.splitlines()) == 1 and p.stdout == "" and not (d / "out.h5").exists()
        return cls, what, p.returncode, err, ok


def table(rows) -> str:
    out = ["| class | input | exit | message |", "|---|---|---|---|"]
    for cls, what, code, err, ok in rows:
        msg = " ".join(err.split()).replace("|", "\\|")
        flag = "" if ok else " **(not one line / not exit 2)**"
        out.append(f"| {cls} | {what} | {code} | `{msg}`{flag} |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", action="store_true", help="replace the table of README.md's '## Bad input' section")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    with ThreadPoolExecutor(args.workers) as ex:
        rows = list(ex.map(run_case, CASES))
    md = table(rows)
    print(md)
    if args.readme:
        readme = ROOT / "README.md"
        text = readme.read_text()
        head, sep, rest = text.partition("\n## Bad input\n")
        if not sep:
            print("README.md has no '## Bad input' section", file=sys.stderr)
            return 1
        lines = rest.split("\n")
        start = next(i for i, ln in enumerate(lines) if ln.startswith("| class |"))
        end = next(i for i in range(start, len(lines)) if not lines[i].startswith("|"))
        readme.write_text(head + sep + "\n".join(lines[:start] + md.split("\n") + lines[end:]))
    return 0 if all(r[-1] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
