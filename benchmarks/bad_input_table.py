"""The docs' "Bad input" table (docs/reference/errors-and-limits.md): every class of bad input and the one line ilcrun gives for it.

Each case writes `exp.yaml` (the paper's arm, configs/two_link_literal.yaml on a 2 s horizon with dt 5 ms,
3 iterations, feedback scale -0.5), `two_link.urdf` and `sw.yaml` (a 3-point sweep of it) into a temporary folder,
changes one thing, runs `python -m ilcrun run exp.yaml -q -o out.h5 [--set ...]` there as a real process (or another
command: `sweep`, `report`, `rerun` of a damaged copy of a real result file) and records its exit code and stderr.
A case whose output is not exactly one line with the expected exit code (2 for bad input, 1 for a failure during
the run), or bad input that leaves a result file behind, is flagged in the table (and the script exits 1), so the table
doubles as a check. The disk-full and read-only cases write into a tmpfs (1.3 MB, or mounted read-only) when the
script may mount one (root), and are left out otherwise.

    python benchmarks/bad_input_table.py            # print the markdown table
    python benchmarks/bad_input_table.py --docs     # and replace the table in docs/reference/errors-and-limits.md
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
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
    ("safety", "`safety.q_max: -1`", dict(mut=put("safety", {"q_max": -1}))),
    ("safety", "`safety.u_max: [1, 2]` (1 input)", dict(mut=put("safety", {"u_max": [1, 2]}))),
    ("safety", "`q0: [7, 0]` (outside the default envelope, 2 pi)", dict(mut=put("q0", [7, 0]))),
    ("law", "`--set controller.feedback.scale=-1` (I + scale Ups_r singular)", dict(args=["--set", "controller.feedback.scale=-1"])),
    ("--set", "`--set controller.gain=1` (no such field)", dict(args=["--set", "controller.gain=1"])),
    ("--set", "`--set robot.urdf.path=x` (inside a value)", dict(args=["--set", "robot.urdf.path=x"])),
    ("--set", "`--set controller.feedback.upsilon.7=5`", dict(args=["--set", "controller.feedback.upsilon.7=5"])),
    ("--set", "`--set controller.epsilon` (no `=`)", dict(args=["--set", "controller.epsilon"])),
    ("--set", "`--set controller.epsilon=2`", dict(args=["--set", "controller.epsilon=2"])),
    ("--set", "`--set robot.actuated=[wrist]`", dict(args=["--set", "robot.actuated=[wrist]"])),
    ("result file", "`-o exp.yaml` (exists, no `--force`)", dict(args=["-o", "exp.yaml"])),
    ("result file", "`-o exp.yaml --force` (the config being run)", dict(args=["-o", "exp.yaml", "--force"])),
    ("result file", "`-o fifo.yaml --force` (a FIFO; also symlinks, devices such as `/dev/null`, sockets)",
     dict(fifo=True, args=["-o", "fifo.yaml", "--force"])),
    ("result file", "`-o exp.yaml/r.h5` (the folder is a file)", dict(args=["-o", "exp.yaml/r.h5"])),
]


def _line(text: str, old: str, new: str, count: int = 1) -> str:
    assert old in text, old
    return text.replace(old, new, count)


def bomb(levels: int = 9) -> str:
    """A YAML alias bomb: 10^levels values if expanded, a few hundred bytes of text."""
    out = ["bomb0: &b0 [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]"]
    for i in range(1, levels):
        out.append(f"bomb{i}: &b{i} [" + ", ".join([f"*b{i - 1}"] * 10) + "]")
    return "\n".join(out)


def with_bomb(text: str) -> str:
    """exp.yaml whose robot.stiffness is the bomb (anchors defined in an unknown top-level key come first)."""
    lines = text.split("\n")
    i = next(k for k, ln in enumerate(lines) if ln.startswith("  stiffness:"))
    j = next(k for k in range(i + 1, len(lines)) if not lines[k].startswith("  - "))
    lines[i:j] = ["  stiffness: *b8"]
    return "anchors:\n" + "\n".join("  " + ln for ln in bomb().split("\n")) + "\n" + "\n".join(lines)


def dup_key(text: str, key: str, value: str) -> str:
    """The same top-level key a second time at the end of the file."""
    return text + f"{key}: {value}\n"


def dup_nested(text: str) -> str:
    return _line(text, "  epsilon: 0.9\n", "  epsilon: 0.9\n  kappa: 2.0\n  epsilon: 0.5\n")


URDF_MESH = URDF.replace('<link name="tip"/>', '<link name="tip"><visual><geometry><mesh/></geometry></visual></link>')
URDF_MIMIC = URDF.replace('<child link="link2"/>', '<child link="link2"/>\n    <mimic joint="shoulder" multiplier="1"/>')
URDF_NO_INERTIAL = re.sub(r"<inertial>.*?</inertial>", "", URDF, flags=re.S)


def chain_urdf(n: int) -> str:
    """A chain of n revolute joints (issue 25's corpus: 500 ran out of 4 GB, 5000 crashed before the size bound)."""
    inertia = '<inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/>'
    parts = ['<robot name="chain">', f'<link name="l0"><inertial><mass value="1"/>{inertia}</inertial></link>']
    for i in range(1, n + 1):
        parts.append(f'<link name="l{i}"><inertial><mass value="0.1"/>{inertia}</inertial></link>')
        parts.append(f'<joint name="j{i}" type="revolute"><parent link="l{i - 1}"/><child link="l{i}"/>'
                     '<origin xyz="0 0 -0.1"/><axis xyz="0 1 0"/></joint>')
    return "\n".join(parts + ["</robot>"])
M = '<mass value="0.55"/>'
LONG_SUM = "+".join(["0.0009"] * 1000)


def _damage(kind: str):
    """A function (good run file, copy) -> None that damages the copy."""
    def flip(src, dst):
        import h5py

        with h5py.File(src, "r") as f:
            off = f["iterations/0001/q"].id.get_chunk_info(0).byte_offset
        b = bytearray(Path(src).read_bytes())
        for i in range(off + 10, off + 40):
            b[i] ^= 0xFF
        Path(dst).write_bytes(bytes(b))

    def edit(fn):
        def f(src, dst):
            import h5py

            shutil.copyfile(src, dst)
            with h5py.File(dst, "r+") as h:
                fn(h)
        return f

    def shape(h):
        import numpy as np

        del h["iterations/0001/q"]
        h["iterations/0001/q"] = np.zeros((3, 3))

    def urdf_num(h):
        del h["model/urdf"]
        h["model/urdf"] = 3.0

    def ext(h):
        import h5py

        h["extra"] = h5py.ExternalLink("/etc/hostname", "/data")

    def no_key(h):
        del h["points/0001"].attrs["params_key"]
        h.attrs["status"] = "incomplete"

    def del_u(h):
        del h["iterations/0002/u"]

    return {"flip": flip, "shape": edit(shape), "urdf_num": edit(urdf_num), "ext": edit(ext), "no_key": edit(no_key),
            "del_u": edit(del_u), "copy": edit(lambda h: None)}[kind]


# cases of other commands: (class, input, how) with how["cmd"] the command line after `python -m ilcrun`
MORE = [
    ("duplicate key", "`iterations:` twice in the file", dict(text=lambda t: dup_key(t, "iterations", "5"))),
    ("duplicate key", "`controller.epsilon:` twice", dict(text=dup_nested)),
    ("duplicate key", "sweep file: the axis `controller.epsilon` twice",
     dict(sweep="base: exp.yaml\naxes:\n  controller.epsilon: [0.3, 0.5]\n  controller.epsilon: [0.7]\n", cmd=["sweep", "sw.yaml", "-q", "-o", "out.h5"])),
    ("YAML limits", "an alias bomb in a typed field (`robot.stiffness: *b8`, 10^9 values expanded)", dict(text=with_bomb)),
    ("YAML limits", "a recursive alias (`q0: &a [*a]`)", dict(text=lambda t: t + "q0: &a [*a]\n" if "q0:" not in t else t)),
    ("YAML limits", "100 levels of nested lists in `q0`", dict(text=lambda t: t + "q0: " + "[" * 100 + "1" + "]" * 100 + "\n")),
    ("YAML limits", "a 2 MB config (a long comment)", dict(text=lambda t: t + "# " + "x" * 2_000_000 + "\n")),
    ("YAML limits", "`ilcrun run /dev/zero`", dict(cmd=["run", "/dev/zero", "-q", "-o", "out.h5"])),
    ("YAML limits", "the config is a FIFO", dict(fifo=True, cmd=["run", "fifo.yaml", "-q", "-o", "out.h5"])),
    ("expression", "`--set controller.epsilon=0.0009+...` (1,000 terms)", dict(args=["--set", f"controller.epsilon={LONG_SUM}"])),
    ("expression", "`--set controller.epsilon=1+1+...` (300 terms, 599 characters)", dict(args=["--set", "controller.epsilon=" + "+".join(["1"] * 300)])),
    ("expression", "`--set controller.epsilon=` 210 nested parentheses", dict(args=["--set", "controller.epsilon=" + "(" * 210 + "0.5" + ")" * 210])),
    ("URDF numbers", "`<mass value=\"nan\">`", dict(urdf=URDF.replace(M, '<mass value="nan"/>', 1))),
    ("URDF numbers", "`<mass value=\"abc\">`", dict(urdf=URDF.replace(M, '<mass value="abc"/>', 1))),
    ("URDF numbers", "`<mass value=\"1e309\">` (overflows to inf)", dict(urdf=URDF.replace(M, '<mass value="1e309"/>', 1))),
    ("URDF numbers", "`<origin xyz=\"0 0\">` (two components)", dict(urdf=URDF.replace('<origin xyz="0 0 -0.089" rpy="0 0 0"/>', '<origin xyz="0 0" rpy="0 0 0"/>', 1))),
    ("URDF numbers", "`<limit effort=\"x\">`", dict(urdf=URDF.replace('effort="1000"', 'effort="x"', 1))),
    ("URDF model", "a `<mimic>` joint", dict(urdf=URDF_MIMIC)),
    ("URDF model", "`<mass value=\"-1\">`", dict(urdf=URDF.replace(M, '<mass value="-1"/>', 1))),
    ("URDF model", "`<mass value=\"0\">` on a moving link", dict(urdf=URDF.replace(M, '<mass value="0"/>', 1))),
    ("URDF model", "inertia with `iyy=\"-0.01\"`", dict(urdf=URDF.replace('iyy="0.01"', 'iyy="-0.01"', 1))),
    ("URDF model", "inertia with `ixy=\"0.5\"` (not positive definite)", dict(urdf=URDF.replace('ixy="0"', 'ixy="0.5"', 1))),
    ("URDF model", "`<axis xyz=\"0 0 0\">` on a revolute joint", dict(urdf=URDF.replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>', 1))),
    ("URDF model", "urdfdom prints `Error:` but builds (a `<mesh>` without filename)", dict(urdf=URDF_MESH)),
    ("URDF model", "a chain of 500 moving joints (at most 100)", dict(urdf=chain_urdf(500))),
    ("extreme model", "no `<inertial>` at all (a zero-mass chain)", dict(urdf=URDF_NO_INERTIAL)),
    ("extreme model", "`<mass value=\"1e308\">` on both links", dict(urdf=URDF.replace(M, '<mass value="1e308"/>'))),
    ("extreme model", "`--set robot.stiffness=1e308`", dict(args=["--set", "robot.stiffness=1e308"])),
    ("extreme model", "`--set robot.damping=1e308`", dict(args=["--set", "robot.damping=1e308"])),
    ("extreme model", "`--set robot.armature=1e308`", dict(args=["--set", "robot.armature=1e308"])),
    ("extreme model", "`--set robot.armature=[1e15,0]` (M ill-conditioned)", dict(args=["--set", "robot.armature=[1e15, 0]"])),
    ("extreme model", "`--set robot.gravity=[0,0,1e308]`", dict(args=["--set", "robot.gravity=[0, 0, 1e308]"])),
    ("extreme model", "`--set robot.rest=1e308`", dict(args=["--set", "robot.rest=1e308"])),
    ("extreme model", "`--set output.C=[[1e308,1e308]]`", dict(args=["--set", "output.C=[[1e308, 1e308]]"])),
    ("extreme model", "`--set reference.tf=1e-300`", dict(args=["--set", "reference.tf=1e-300"])),
    ("extreme model", "`--set q0=1e300`", dict(args=["--set", "q0=1e300"])),
    ("disturbance", "`apply: iterations`, `iterations: [5]` with 3 iterations",
     dict(mut=lambda r: r["disturbances"][0].update(apply="iterations", iterations=[5]))),
    ("disturbance", "`apply: iterations`, `iterations: [-1]`",
     dict(mut=lambda r: r["disturbances"][0].update(apply="iterations", iterations=[-1]))),
    ("disturbance", "`iterations: [1]` with `apply: evaluation`", dict(mut=lambda r: r["disturbances"][0].update(iterations=[1]))),
    ("total work", "`--set horizon=2000 --set iterations=1000` (4e8 samples)",
     dict(args=["--set", "horizon=2000", "--set", "iterations=1000", "--set", "reference.tf=1", "--set", "disturbances=[]"])),
    ("total work", "sweep of 1000 x 1000 points",
     dict(sweep="base: exp.yaml\naxes:\n  controller.epsilon: {start: 0.1, stop: 0.9, num: 1000}\n"
                "  controller.feedback.scale: {start: -0.9, stop: -0.1, num: 1000}\n",
          cmd=["sweep", "sw.yaml", "-q", "-o", "out.h5"])),
    ("damaged result", "`report` of a file with flipped bytes in `/iterations/0001/q`", dict(damage="flip", cmd=["report", "bad.h5", "-q", "-o", "rep"])),
    ("damaged result", "`report` of a file whose `/iterations/0001/q` is 3 x 3", dict(damage="shape", cmd=["report", "bad.h5", "-q", "-o", "rep"])),
    ("damaged result", "`report` of a file with an external link", dict(damage="ext", cmd=["report", "bad.h5", "-q", "-o", "rep"])),
    ("damaged result", "`learn` from a file whose `/iterations/0002/u` was deleted",
     dict(damage="del_u", cmd=["learn", "exp.yaml", "bad.h5", "-q", "-o", "next.csv"])),
    ("total work", "`continue -n 2000000` of a finished run (8e8 samples)",
     dict(damage="copy", cmd=["continue", "bad.h5", "-n", "2000000", "-q", "-o", "out.h5"])),
    ("damaged result", "`rerun` of a file with a numeric `/model/urdf`", dict(damage="urdf_num", cmd=["rerun", "bad.h5", "-q", "-o", "out.h5"])),
    ("damaged result", "`rerun` of a file with flipped bytes", dict(damage="flip", cmd=["rerun", "bad.h5", "-q", "-o", "out.h5"])),
    ("damaged result", "`rerun` of a file with an external link", dict(damage="ext", cmd=["rerun", "bad.h5", "-q", "-o", "out.h5"])),
    ("damaged result", "`sweep --resume` of a file whose point 1 has no `params_key`",
     dict(damage="no_key", cmd=["sweep", "sw.yaml", "-q", "--resume", "-o", "bad.h5"])),
    ("sweep", "`-o exp.yaml/s.h5` (the folder is a file)", dict(cmd=["sweep", "sw.yaml", "-q", "-o", "exp.yaml/s.h5"])),
    ("sweep", "`-o` in a read-only folder (a tmpfs mounted read-only)",
     dict(tmpfs="64k", ro=True, cmd=["sweep", "sw.yaml", "-q", "-o", "FULL/s.h5"])),
    ("result file", "`ilcrun run -o` in a read-only folder (a tmpfs mounted read-only)",
     dict(tmpfs="64k", ro=True, cmd=["run", "exp.yaml", "-q", "-o", "FULL/r.h5"])),
    ("sweep", "a worker process killed (`kill -9`) while it simulates (`--workers 2 --chunk 1`, 4 s horizon)",
     dict(kill_worker=True, expect=1, sweep="base: exp.yaml\naxes:\n  controller.epsilon: [0.2, 0.3, 0.4, 0.5]\n",
          mut=lambda r: r.update(horizon=4.0, dt=0.002, iterations=4),
          cmd=["sweep", "sw.yaml", "-q", "-o", "out.h5", "--workers", "2", "--chunk", "1"])),
    ("sweep", "`--scheduler nonsense`", dict(cmd=["sweep", "sw.yaml", "-q", "-o", "out.h5", "--scheduler", "nonsense"])),
    ("sweep", "`--scheduler tcp://127.0.0.1:1` (no scheduler there)", dict(cmd=["sweep", "sw.yaml", "-q", "-o", "out.h5", "--scheduler", "tcp://127.0.0.1:1"])),
    ("command line", "`ilcrun run exp.yaml --bogus`", dict(cmd=["run", "exp.yaml", "--bogus"])),
    ("command line", "`ilcrun sweep sw.yaml --workers 0`", dict(cmd=["sweep", "sw.yaml", "--workers", "0"])),
    ("command line", "`ilcrun run exp.yaml --max-work 0`", dict(cmd=["run", "exp.yaml", "--max-work", "0"])),
    ("disk full", "`-o` on a 1.3 MB tmpfs, `--set iterations=40` (the trials that fit are kept)",
     dict(tmpfs="1300k", expect=1, keep=True, args=["--set", "iterations=40"], cmd=["run", "exp.yaml", "-q", "-o", "FULL/out.h5"])),
]
CASES += MORE

SWEEP = "base: exp.yaml\naxes:\n  controller.epsilon: [0.3, 0.5, 0.7]\n"
_GOOD: dict[str, Path] = {}


def good_files(root: Path) -> dict[str, Path]:
    """A real run file and a real sweep file of the base case (made once per script run)."""
    if not _GOOD:
        (root / "two_link.urdf").write_text(URDF)
        (root / "exp.yaml").write_text(yaml.safe_dump(base_raw(), sort_keys=False))
        (root / "sw.yaml").write_text(SWEEP)
        for cmd in (["run", "exp.yaml", "-q", "-o", "good_run.h5"], ["sweep", "sw.yaml", "-q", "-o", "good_sweep.h5"]):
            subprocess.run([sys.executable, "-m", "ilcrun", *cmd], cwd=root, check=True, capture_output=True, timeout=300)
        _GOOD.update(run=root / "good_run.h5", sweep=root / "good_sweep.h5")
    return _GOOD


def _cpu_ticks(pid: int) -> int:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])
    except (OSError, IndexError, ValueError):
        return 0


def run_and_kill_a_worker(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """Start a sweep with a process pool and kill -9 one of its busy workers (found in /proc) while it simulates."""
    proc = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120 and proc.poll() is None:
        kids = [int(x.name) for x in Path("/proc").iterdir() if x.name.isdigit() and _parent(int(x.name)) == proc.pid]
        busy = [k for k in kids if _cpu_ticks(k) > 30]
        if busy:
            os.kill(busy[0], signal.SIGKILL)
            break
        time.sleep(0.05)
    out, err = proc.communicate(timeout=300)
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def _parent(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


def can_mount() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("mount") is not None


def run_case(case, good: dict[str, Path] | None = None) -> tuple[str, str, int, str, bool]:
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
        (d / "sw.yaml").write_text(how.get("sweep", SWEEP))
        if how.get("fifo"):
            os.mkfifo(d / "fifo.yaml")
        if "damage" in how:
            _damage(how["damage"])(good["sweep" if how["damage"] == "no_key" else "run"], d / "bad.h5")
        mounted = None
        cmd = how.get("cmd", ["run", "exp.yaml", "-q", "-o", "out.h5"])
        if "tmpfs" in how:
            mounted = d / "FULL"
            mounted.mkdir()
            opts = f"size={how['tmpfs']}" + (",ro" if how.get("ro") else "")
            subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(mounted)], check=True)
        try:
            if how.get("kill_worker"):
                p = run_and_kill_a_worker([sys.executable, "-m", "ilcrun", *cmd], d)
            else:
                p = subprocess.run([sys.executable, "-m", "ilcrun", *cmd, *how.get("args", [])],
                                   cwd=d, capture_output=True, text=True, timeout=300)
            kept = sorted(x.name for x in mounted.iterdir()) if mounted is not None else []
        finally:
            if mounted is not None:
                subprocess.run(["umount", str(mounted)], check=False)
        err = p.stderr.strip().replace(str(d) + "/", "").replace(str(d), ".").replace(str(ROOT), "<checkout>")
        err = re.sub(r"\.(\w+\.h5)\.\d+\.tmp", r".\1.<pid>.tmp", err)
        left = [x for x in ("out.h5", "exp.yaml/s.h5") if (d / x).exists()]
        ok = (p.returncode == how.get("expect", 2) and len(err.splitlines()) == 1 and p.stdout == ""
              and (not left or how.get("expect", 2) != 2)  # bad input writes nothing; a failed run keeps its part
              and (not how.get("keep") or bool(kept)))
        return cls, what, p.returncode, err, ok


def table(rows) -> str:
    out = ["| class | input | exit | message |", "|---|---|---|---|"]
    for cls, what, code, err, ok in rows:
        msg = " ".join(err.split()).replace("|", "\\|")
        flag = "" if ok else " **(not one line / not the expected exit code / a file left)**"
        out.append(f"| {cls} | {what} | {code} | `{msg}`{flag} |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--docs", action="store_true",
                    help="replace the table of docs/reference/errors-and-limits.md's '## Bad input' section")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    cases = [c for c in CASES if ("tmpfs" not in c[2] or can_mount()) and ("kill_worker" not in c[2] or Path("/proc").is_dir())]
    with tempfile.TemporaryDirectory(prefix="ilcrun-good-") as g:
        good = good_files(Path(g))
        with ThreadPoolExecutor(args.workers) as ex:
            rows = list(ex.map(lambda c: run_case(c, good), cases))
    md = table(rows)
    print(md)
    if args.docs:
        readme = ROOT / "docs" / "reference" / "errors-and-limits.md"
        text = readme.read_text()
        head, sep, rest = text.partition("\n## Bad input\n")
        if not sep:
            print(f"{readme} has no '## Bad input' section", file=sys.stderr)
            return 1
        lines = rest.split("\n")
        start = next(i for i, ln in enumerate(lines) if ln.startswith("| class |"))
        end = next(i for i in range(start, len(lines)) if not lines[i].startswith("|"))
        readme.write_text(head + sep + "\n".join(lines[:start] + md.split("\n") + lines[end:]))
    return 0 if all(r[-1] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
