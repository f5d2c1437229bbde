"""The README's commands are real, so a README whose commands rot fails CI.

* every ``wag-plan ...`` command of its shell blocks parses with the real parser
  (``wag_plan.cli.build_parser()``), and none names an option removed after git f9f5d1d;
* the pipeline commands run, as written plus tiny overrides appended (argparse keeps the last value
  of an option), in a scratch folder on a tiny collected dataset: collect -> train-encoder -> encode
  -> train -> train-proposal -> export-episodes -> evaluate -> compare, the checkpoint assembled from
  what they trained (what ``reproduce`` does);
* its Python blocks run; its test command is CI's; its links resolve; it stays <= 250 lines.

Placeholders the README defines ("Commands below"): ``CKPT`` a checkpoint folder (here the one
assembled from the trained outputs), ``results/A`` and ``results/B`` two ``evaluate --out`` folders
(here the first two evaluations' results).
"""

from __future__ import annotations

import re
import shlex
import shutil
from pathlib import Path

import pytest

from wag_plan.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_LINES = 250
# Removed after git f9f5d1d (docs/EXPERIMENTS.md, "Options removed"); a README naming one is stale.
REMOVED = ("cem-grad", "cem-policy-grad", "--refine-steps", "--refine-lr", "--precision", "--late-blocks")

# Appended to each smoke-run command, by command name: budgets small enough to run in seconds.
TINY = {
    "collect": ["--episodes", "2", "--val-episodes", "2", "--episode-steps", "60", "--workers", "1", "--no-progress"],
    "derive": ["--episodes", "4", "--val-episodes", "2", "--workers", "1", "--no-progress"],
    "data-stats": [],
    "train-encoder": ["--steps", "2", "--val-every", "2", "--batch-size", "4", "--threads", "1"],
    "encoder-report": ["--frames", "16", "--threads", "1"],
    "encode": ["--threads", "1"],
    "train": ["--epochs", "1", "--batch-size", "16", "--threads", "1", "--no-progress", "--max-episodes", "2"],
    "train-proposal": ["--epochs", "1", "--batch-size", "16", "--width", "32", "--hidden-layers", "1",
                       "--threads", "1", "--no-progress"],
    "export-episodes": [],
    "evaluate": ["--seeds", "0", "--episodes", "1", "--samples", "8", "--elites", "2", "--iterations", "1",
                 "--workers", "1", "--video-episodes", "1", "--threads", "1", "--no-progress"],
    "compare": [],
}
TINY_CJEPA = ["--depth", "1", "--heads", "4", "--mlp-width", "32"]  # C-JEPA's paper size takes seconds a step
# Parsed only, with why they are not run here:
NOT_RUN = {
    "import-zarr": "needs a Diffusion Policy zarr store (tests/test_data_zarr.py imports a small one)",
    "reproduce": "runs every stage at full size; each stage is smoke-run here as its own README command",
    "lab": "the README only points to `wag-plan lab --help`",
}
# The pipeline's order, so that each command finds what the earlier ones wrote.
STAGES = ("collect", "derive", "data-stats", "train-encoder", "encoder-report", "encode", "train", "train-proposal",
          "export-episodes", "evaluate", "compare")
# The assembled checkpoint's files, from the README's training commands' outputs.
CHECKPOINT = "checkpoints/pusht"
CHECKPOINT_FILES = {"encoder.pt": "runs/encoder.pt", "wag.pt": "runs/wag/best.pt", "cjepa.pt": "runs/cjepa/best.pt",
                    "proposal.pt": "runs/proposal/best.pt"}


def readme_text() -> str:
    return README.read_text(encoding="utf-8")


def code_blocks(text: str, languages: tuple[str, ...]) -> list[str]:
    """The bodies of the fenced blocks whose language is one of ``languages``."""
    return [m.group(2) for m in re.finditer(r"^```(\w*)\n(.*?)^```", text, flags=re.S | re.M)
            if m.group(1) in languages]


def readme_commands(text: str) -> list[list[str]]:
    """Every ``wag-plan`` command of the shell blocks as argv (``wag-plan`` first): line continuations
    joined, comments dropped, ``a && b`` split."""
    commands = []
    for block in code_blocks(text, ("bash", "sh", "")):
        for line in block.replace("\\\n", " ").splitlines():
            tokens = shlex.split(line, comments=True)
            segment: list[str] = []
            for token in [*tokens, "&&"]:
                if token != "&&":
                    segment.append(token)
                    continue
                if segment and segment[0] == "wag-plan":
                    commands.append(segment)
                segment = []
    return commands


COMMANDS = readme_commands(readme_text())


def _id(argv: list[str]) -> str:
    return " ".join(argv[1:])[:70]


def test_readme_has_commands_of_every_pipeline_part():
    names = {argv[1] for argv in COMMANDS if len(argv) > 1}
    assert set(STAGES) | {"reproduce", "import-zarr"} <= names, sorted(names)


@pytest.mark.parametrize("argv", COMMANDS, ids=_id)
def test_readme_command_parses(argv, capsys):
    assert not [t for t in argv if t in REMOVED or t.startswith(REMOVED)], f"removed option in: {argv}"
    parser = build_parser()
    if "--help" in argv:
        with pytest.raises(SystemExit) as done:
            parser.parse_args(argv[1:])
        assert done.value.code == 0
        assert capsys.readouterr().out
        return
    try:
        args = parser.parse_args(argv[1:])
    except SystemExit as err:  # argparse reports the error on stderr and exits 2
        pytest.fail(f"README command does not parse: {' '.join(argv)}\n{capsys.readouterr().err}")
        raise err
    assert getattr(args, "func", None) is not None, argv


def test_readme_test_command_is_what_ci_runs():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    marker = next(i for i, line in enumerate(ci) if "The README's test command, exactly" in line)
    test_command = ci[marker + 1].strip()
    assert any(block.strip() == test_command for block in code_blocks(readme_text(), ("bash",))), test_command


def test_readme_is_short():
    assert len(readme_text().splitlines()) <= MAX_LINES


def _anchor(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_readme_links_resolve():
    text = readme_text()
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links
    for link in links:
        if link.startswith("http"):
            continue
        path, _, anchor = link.partition("#")
        target = ROOT / path
        assert target.is_file(), link
        if anchor:
            headings = re.findall(r"^#+ (.+)$", target.read_text(encoding="utf-8"), flags=re.M)
            assert anchor in {_anchor(h) for h in headings}, link
    picture = ROOT / "docs" / "episode.png"
    assert picture.stat().st_size < 300_000


def test_readme_python_blocks_run(tmp_path, monkeypatch, capsys, one_torch_thread):
    """The Python API snippets run as written, on the shipped checkpoint, writing into a scratch folder."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "checkpoints").symlink_to(ROOT / "checkpoints", target_is_directory=True)
    blocks = code_blocks(readme_text(), ("python",))
    assert len(blocks) >= 5
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {"__name__": "readme"})
    printed = capsys.readouterr().out
    assert "torch.Size([4, 3, 2]) torch.Size([4]) torch.Size([30, 4])" in printed
    assert "torch.Size([1, 5, 4, 128]) torch.Size([1, 5, 4])" in printed
    assert (tmp_path / "results" / "api" / "results.json").is_file()


def _smoke_argv(argv: list[str], results: list[str]) -> list[str]:
    """The README command with its placeholders filled and the tiny overrides appended."""
    name = argv[1]
    args = [t.replace("CKPT", CHECKPOINT) for t in argv[1:]]
    if name == "compare":
        args = ["compare", *results[:2]]
    extra = list(TINY[name])
    if name == "train" and "cjepa" in args:
        extra += TINY_CJEPA
    if name == "evaluate" and "--out" not in args:
        extra += ["--out", f"results/smoke{len(results)}"]
    return [*args, *extra]


def _assemble_checkpoint() -> None:
    out = Path(CHECKPOINT)
    out.mkdir(parents=True, exist_ok=True)
    for name, source in CHECKPOINT_FILES.items():
        shutil.copyfile(source, out / name)


def test_readme_pipeline_commands_run(tmp_path, monkeypatch, one_torch_thread):
    """The README's pipeline in a scratch folder, each command as written plus TINY's overrides."""
    monkeypatch.chdir(tmp_path)
    runnable = [argv for argv in COMMANDS if argv[1] in STAGES and "--help" not in argv]
    skipped = [argv for argv in COMMANDS if argv[1] not in STAGES]
    assert all(argv[1] in NOT_RUN for argv in skipped), [a for a in skipped if a[1] not in NOT_RUN]
    runnable.sort(key=lambda argv: STAGES.index(argv[1]))  # stable: the README's order within a stage
    results: list[str] = []
    for argv in runnable:
        if argv[1] == "collect" and "--resume" in argv:
            continue  # resuming needs an interrupted collect (tests/test_data_collect.py interrupts one)
        if argv[1] in ("export-episodes", "evaluate") and not Path(CHECKPOINT, "wag.pt").exists():
            _assemble_checkpoint()
        smoke = _smoke_argv(argv, results)
        assert main(smoke) == 0, f"README command failed: {' '.join(argv)}\n(run as: wag-plan {' '.join(smoke)})"
        if argv[1] == "evaluate":  # its last --out is where it wrote
            results.append(smoke[len(smoke) - smoke[::-1].index("--out")])
    assert len(results) >= 2 and all(Path(r, "results.json").is_file() for r in results)
    assert sorted(Path("results/video").glob("*.png")), "evaluate --video wrote no frame strip"
