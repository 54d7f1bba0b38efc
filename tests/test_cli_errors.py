"""The command line as a user meets it: every default visible in --help, bad input reported on one line with exit
code 2 before any model loads, bugs keeping their traceback, and what real checkpoints need installed."""

from __future__ import annotations

import io
import json
import random
import shutil

import numpy as np
import pytest
import torch
import typer.core
import typer.main
from typer.testing import CliRunner

from omnieqa.cli import app
from omnieqa.errors import OmniEQAError
from omnieqa.images import write_image

runner = CliRunner()
WIDE = {"COLUMNS": "400"}  # no wrapping inside the help's boxes


def _commands(command, path=()):
    """(argv prefix, command) of every command and group of the app."""
    yield path, command
    for name, sub in getattr(command, "commands", {}).items():
        yield from _commands(sub, (*path, name))


def _options(command):
    return [p for p in command.params if isinstance(p, typer.core.TyperOption) and not p.required]


def _shown(option) -> str:
    """What Typer's own show_default prints for `option`: its text in parentheses, else its value."""
    if isinstance(option.show_default, str):
        return f"({option.show_default})"
    value = option.default
    return ", ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


def test_help_shows_every_default_of_every_option():
    """Every optional option of every command shows its default in --help through Typer's own show_default
    (a text where the value alone would not say it), nothing rewriting the help."""
    root = typer.main.get_command(app)
    seen = 0
    for path, command in _commands(root):
        result = runner.invoke(app, [*path, "--help"], env=WIDE)
        assert result.exit_code == 0, result.output
        text = " ".join(result.output.split())
        options = _options(command)
        # one visible default per option: a new option without one fails here
        assert text.count("[default: ") == len(options), (path, result.output)
        for option in options:
            assert option.show_default not in (False, None) and "[default:" not in (option.help or ""), option.name
            assert f"[default: {_shown(option)}]" in text, (path, option.name)
        seen += len(options)
    assert seen > 50
    select = " ".join(runner.invoke(app, ["select", "--help"], env=WIDE).output.split())
    assert "How many views: 5, or for eval run several K values (1,3,5 or 1-10). [default: (the method's, 5)]" in select
    assert "Cube face size in px. [default: (a quarter of the frame width)]" in select
    assert "[default: (cuda when available)]" in select and "[default: (off)]" in select
    from omnieqa.presets import preset_names

    assert f"Preset ({', '.join(preset_names())}) or a variant" in select  # a new preset is listed by itself
    assert "ours-refine" in preset_names()


@pytest.fixture(scope="module")
def tiny_episode(tmp_path_factory):
    """Three 64x32 equirectangular frames."""
    root = tmp_path_factory.mktemp("episode")
    rng = np.random.default_rng(0)
    for i in range(3):
        write_image(root / f"{i:05d}.png", rng.integers(0, 256, (32, 64, 3), dtype=np.uint8))
    return root


@pytest.fixture
def no_model_loads(monkeypatch):
    """Any model or answerer load fails the test: every setting must be checked before."""
    def refuse(*args, **kwargs):
        raise AssertionError("a model was loaded before the settings were checked")

    import omnieqa.answer
    import omnieqa.evaluation.runs
    import omnieqa.models
    import omnieqa.pipeline

    for module in (omnieqa.models, omnieqa.pipeline, omnieqa.evaluation.runs):
        monkeypatch.setattr(module, "load_model", refuse)
    monkeypatch.setattr(omnieqa.answer, "load_answerer", refuse)


def one_line_error(result, *fragments: str) -> str:
    """The single error line of a run that must exit 2, checked to contain every fragment."""
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "a_file"
    path.write_text("not a folder")
    return path


def test_ingest_and_project_reject_bad_settings_before_loading(tiny_episode, tmp_path, a_file, no_model_loads):
    ingest = ["ingest", str(tiny_episode), "--model", "lite", "--out", str(tmp_path / "out"), "--cache",
              str(tmp_path / "cache"), "-q"]
    cases = [
        (["--face-size", "100000"], ["face size 100000", "frames' width (64 px)"]),
        (["--face-size", "0"], ["face size 0", "positive"]),
        (["--face-size", "-3"], ["face size -3"]),
        (["--keep", "everything"], ["keep 'everything'", "all, embeddings"]),
        (["--interpolation", "cubic"], ["interpolation 'cubic'", "bicubic"]),
        (["--device", "bogus"], ["device 'bogus'"]),
        (["--cache", str(a_file)], [str(a_file), "is a file", "memory cache"]),
        (["--out", str(a_file)], [str(a_file), "is a file", "output folder"]),
        (["--out", str(a_file / "sub")], [str(a_file), "is a file"]),
        (["--model", "nope:x"], ["model spec 'nope:x'"]),
    ]
    if not torch.cuda.is_available():
        cases.append((["--device", "cuda"], ["device 'cuda'", "use cpu"]))
    for extra, fragments in cases:
        one_line_error(runner.invoke(app, [*ingest, *extra]), *fragments)
    image = str(tiny_episode / "00000.png")
    for extra, fragments in [(["--face-size", "0"], ["face size 0"]), (["--face-size", "100000"], ["100000"]),
                             (["--interpolation", "x"], ["interpolation 'x'"]),
                             (["--out", str(a_file)], [str(a_file)])]:
        one_line_error(runner.invoke(app, ["project", image, *extra]), *fragments)
    assert not (tmp_path / "out").exists()


def test_zero_face_size_is_rejected_everywhere(tiny_episode, tmp_path, no_model_loads):
    # ingest and project used the default for 0 while select rejected it
    for command in (["ingest", str(tiny_episode)], ["project", str(tiny_episode / "00001.png")],
                    ["select", str(tiny_episode), "where is the bed?", "--model", "lite"]):
        result = runner.invoke(app, [*command, "--face-size", "0", "--out", str(tmp_path / "o")])
        assert "face" in one_line_error(result)


def test_select_and_ask_reject_bad_settings_before_loading(tiny_episode, tmp_path, a_file, no_model_loads):
    select = ["select", str(tiny_episode), "where is the bed?", "--model", "lite", "--cache", str(tmp_path / "c")]
    cases = [
        (["--face-size", "100000"], ["face size 100000"]),
        (["-k", "0"], ["k"]),
        (["--method", "best"], ["unknown method 'best'"]),
        (["--model", "clip"], ["model spec 'clip'"]),
        (["--candidates", "sphere"], ["candidates"]),
        (["--device", "bogus"], ["device 'bogus'"]),
        (["--cache", str(a_file)], [str(a_file), "memory cache"]),
        (["--out", str(a_file)], [str(a_file), "report folder"]),
    ]
    for extra, fragments in cases:
        one_line_error(runner.invoke(app, [*select, *extra]), *fragments)
        ask = ["ask", *select[1:], "--answerer", "hf:org/no-such-vlm", *extra]
        one_line_error(runner.invoke(app, ask), *fragments)


def test_eval_run_rejects_bad_settings_before_loading(tiny_episode, tmp_path, no_model_loads):
    frames = tmp_path / "frames"
    frames.mkdir()
    run = ["eval", "run", "--frames-root", str(frames), "--answerer", "openai:m", "--out",
           str(tmp_path / "p.jsonl"), "--cache", str(tmp_path / "c"), "--limit", "2"]
    cases = [
        (["--k", "x"], ["Invalid value for '-k' / '--k': 'x': expected K values"]),
        (["--k", "0"], ["k 0"]),
        (["--shard", "3/2"], ["shard 3/2"]),
        (["--shard", "x"], ["--shard 'x'"]),
        (["--method", "best"], ["unknown method 'best'"]),
        (["--method", "ours:tau"], ["ours:tau"]),
        (["--setting", "sideways"], ["setting 'sideways'"]),
        (["--source", "mars"], ["--source 'mars'"]),
        (["--subset", "b-eqa"], ["subset 'b-eqa'"]),
        (["--limit", "0"], ["--limit 0"]),
        (["--answerer", "gpt4"], ["answerer spec 'gpt4'"]),
        (["--device", "bogus"], ["device 'bogus'"]),
        (["--out", str(tmp_path)], [str(tmp_path), "is a folder"]),
        # an empty frames root: nothing to predict (item 17's root exists but holds none of the episodes)
        ([], [str(frames), "none of the 1 episodes"]),
    ]
    for extra, fragments in cases:
        one_line_error(runner.invoke(app, [*run, *extra]), *fragments)
    questions = tmp_path / "q.json"
    questions.write_text("{not json")
    one_line_error(runner.invoke(app, [*run, "--questions", str(questions)]), str(questions), "not JSON")
    questions.write_text(json.dumps([{"question": "where?"}]))
    one_line_error(runner.invoke(app, [*run, "--questions", str(questions)]), str(questions), "record 0")
    one_line_error(runner.invoke(app, [*run, "--questions", str(tmp_path / "none.json")]), "none.json")


def test_eval_run_with_a_missing_frames_root_is_an_error(tmp_path, monkeypatch):
    # exited 0 with "0 predictions written"; now it names the folder before any model loads
    root = tmp_path / "no_such_root"
    args = ["eval", "run", "--frames-root", str(root), "--answerer", "openai:m", "--method", "multi-frame",
            "--out", str(tmp_path / "p.jsonl"), "--cache", str(tmp_path / "c"), "--limit", "3"]
    line = one_line_error(runner.invoke(app, args), str(root), "folder not found")
    assert "frames root" in line
    assert not (tmp_path / "p.jsonl").exists()


def test_eval_run_where_no_episode_loads_is_an_error(tmp_path, monkeypatch):
    """Episode folders that exist but hold no frames: every episode is skipped, nothing is predicted."""
    from omnieqa.evaluation.openeqa import load_questions

    first = load_questions("hm3d")[0]
    (tmp_path / "frames" / first.episode_history).mkdir(parents=True)
    args = ["eval", "run", "--frames-root", str(tmp_path / "frames"), "--answerer", "openai:m", "--method",
            "multi-frame", "--out", str(tmp_path / "p.jsonl"), "--cache", str(tmp_path / "c"), "--limit", "1"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and "no predictions were made" in result.output.splitlines()[-1]


def test_judge_report_and_train_reject_bad_settings(tmp_path, no_model_loads):
    preds = tmp_path / "p.jsonl"
    preds.write_text("")
    one_line_error(runner.invoke(app, ["eval", "judge", str(preds), "--judge", "openai:j", "--out",
                                       str(tmp_path)]), str(tmp_path), "is a folder")
    one_line_error(runner.invoke(app, ["eval", "judge", str(tmp_path / "typo.jsonl"), "--judge", "openai:j",
                                       "--out", str(tmp_path / "j.jsonl")]), "typo.jsonl", "file not found")
    one_line_error(runner.invoke(app, ["eval", "judge", str(preds), "--judge", "openai:j", "--out",
                                       str(tmp_path / "j.jsonl"), "--retries", "-1"]), "--retries -1")
    one_line_error(runner.invoke(app, ["eval", "report", str(preds), "--k", "0"]), "--k 0")
    train = ["train", "run", "--vqav2", str(tmp_path), "--out", str(tmp_path / "t")]
    one_line_error(runner.invoke(app, [*train, "--epochs", "0"]), "--epochs 0")
    one_line_error(runner.invoke(app, [*train, "--batch-size", "1"]), "--batch-size 1")
    one_line_error(runner.invoke(app, [*train, "--device", "bogus"]), "device 'bogus'")
    pairs = tmp_path / "pairs.jsonl"
    pairs.write_text('{"image": "a.jpg"}\n')
    one_line_error(runner.invoke(app, [*train, "--pairs", str(pairs)]), str(pairs), "line 1")


def test_a_bug_keeps_its_traceback(tiny_episode, tmp_path, monkeypatch):
    """A ValueError from deep in NumPy is a bug, not bad input: exit 1 with the exception, no one-line error."""
    import omnieqa.ingest

    def broken_sheet(rows, title):
        return np.concatenate([np.zeros((2, 2)), np.zeros(3)])  # NumPy's own ValueError

    monkeypatch.setattr(omnieqa.ingest, "assemble_sheet", broken_sheet)
    result = runner.invoke(app, ["ingest", str(tiny_episode), "--out", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 1 and isinstance(result.exception, ValueError)
    assert type(result.exception) is ValueError and not isinstance(result.exception, OmniEQAError)
    assert "error:" not in result.output
    # the same command with bad input still ends on one line
    one_line_error(runner.invoke(app, ["ingest", str(tiny_episode), "--face-size", "0"]), "face size 0")


def _sentencepiece_siglip(tiny_siglip, folder):
    """The tiny SigLIP with a SentencePiece tokenizer (spiece.model, no tokenizer.json), as google/siglip-*."""
    import sentencepiece as spm
    from transformers import SiglipTokenizer

    from omnieqa.testing import WORDS

    for path in tiny_siglip.iterdir():
        if not path.name.startswith(("tokenizer", "special_tokens")):
            shutil.copy(path, folder / path.name)
    rng = random.Random(0)
    words = [w for w in WORDS if w.isalpha()]
    model = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(" ".join(rng.choices(words, k=6)) for _ in range(400)),
                                   model_writer=model, vocab_size=100, model_type="unigram", pad_id=0, eos_id=1,
                                   unk_id=2, bos_id=-1, hard_vocab_limit=False, minloglevel=2)
    (folder / "spiece.model").write_bytes(model.getvalue())
    SiglipTokenizer(vocab_file=str(folder / "spiece.model"), model_max_length=16).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def spm_siglip(tiny_siglip, tmp_path_factory):
    return _sentencepiece_siglip(tiny_siglip, tmp_path_factory.mktemp("siglip_spm"))


def test_sentencepiece_siglip_checkpoint_works(spm_siglip, tiny_episode, tmp_path):
    """google/siglip-* ship a SentencePiece model: sentencepiece and protobuf are dependencies, and the question
    is tokenized by SentencePiece itself."""
    import sentencepiece as spm
    import tomllib

    from packaging.requirements import Requirement

    from omnieqa.models import load_model

    from conftest import REPO

    declared = {Requirement(r).name for r in
                tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]}
    assert {"sentencepiece", "protobuf", "accelerate"} <= declared  # a clean install has them
    model = load_model(f"siglip:local:{spm_siglip}", device="cpu")
    processor = spm.SentencePieceProcessor(model_file=str(spm_siglip / "spiece.model"))
    question = "where is the red sofa"
    ids = model.tokenizer([question])["input_ids"][0]
    assert ids == processor.encode(question) + [processor.piece_to_id("</s>")]
    result = runner.invoke(app, ["select", str(tiny_episode), question, "--model", f"siglip:local:{spm_siglip}", "-k",
                                 "2", "--cache", str(tmp_path / "c"), "--device", "cpu", "--json", "-q"])
    assert result.exit_code == 0, result.output
    assert len(json.loads(result.stdout)["selected"]) == 2


def test_a_missing_package_is_one_line_naming_it(spm_siglip, tiny_episode, tmp_path, monkeypatch):
    """transformers' own "requires the protobuf library" ImportError, raised by the SigLIP tokenizer as if
    protobuf were not installed, becomes one line with the pip command."""
    from transformers.utils import import_utils

    _, message = import_utils.BACKENDS_MAPPING["protobuf"]
    monkeypatch.setitem(import_utils.BACKENDS_MAPPING, "protobuf", (lambda: False, message))
    result = runner.invoke(app, ["select", str(tiny_episode), "where is the sofa?", "--model", f"siglip:local:{spm_siglip}",
                                 "--cache", str(tmp_path / "c"), "--device", "cpu", "-q"])
    one_line_error(result, "'protobuf' package", "pip install protobuf", str(spm_siglip))


def test_missing_package_names_the_module_of_a_failed_import():
    from omnieqa.errors import MissingPackageError

    def failing_import():
        try:
            import omnieqa_no_such_module  # noqa: F401
        except ImportError as exc:
            raise ImportError("could not import a backend") from exc

    with pytest.raises(ImportError) as caught:
        failing_import()
    error = MissingPackageError.from_import_error(caught.value, "loading X")
    assert str(error) == ("loading X needs the 'omnieqa_no_such_module' package, which is not installed: "
                          "pip install omnieqa_no_such_module")
    assert MissingPackageError.from_import_error(ImportError("cannot import name 'x'"), "y") is None


def test_typers_own_errors_are_one_line(tiny_episode):
    """A bad value, a missing argument or option, an unknown option or command: Typer drew a box of several lines;
    now one "error:" line on stderr naming the problem and where the help is, and exit 2."""
    episode = str(tiny_episode)
    cases = [
        (["select", episode, "q?", "-k", "abc"], ["Invalid value for '-k'", "(see omnieqa select --help)"]),
        (["ask", episode, "q?", "-a", "blind:x", "--gamma", "high"], ["Invalid value for '--gamma'"]),
        (["project"], ["Missing argument 'image'", "omnieqa project --help"]),
        (["eval", "run"], ["Missing option '--frames-root'", "omnieqa eval run --help"]),
        (["select", episode, "q?", "--frob", "x"], ["No such option: --frob"]),
        (["selct"], ["No such command 'selct'", "Did you mean 'select'", "(see omnieqa --help)"]),
        (["render", "scene", "x", "--poses"], ["Option '--poses' requires an argument"]),
        (["serve", "--port", "http"], ["Invalid value for '--port'"]),
        (["ingest"], ["give at least one EPISODE folder"]),  # the command's own typer.BadParameter
    ]
    for args, fragments in cases:
        result = runner.invoke(app, args, prog_name="omnieqa")
        one_line_error(result, *fragments)
        assert result.stdout == "" and result.stderr.count("\n") == 1, (args, result.output)
    for group in (["eval"], ["train"], ["render"]):  # a group named alone still shows its commands
        assert "Commands" in runner.invoke(app, group).output


def _cli_process(*args: str, prelude: str = "", finally_: str = "pass") -> list[str]:
    """argv running `omnieqa ARGS` in a fresh Python after `prelude` (code patching the package), then `finally_`
    (code that runs however the command ends)."""
    import sys

    return [sys.executable, "-c", f"import sys\n{prelude}\nfrom omnieqa.cli import main\n"
            f"sys.argv = ['omnieqa', *sys.argv[1:]]\ntry:\n    main()\nfinally:\n    {finally_}", *args]


def test_a_typer_error_in_a_real_process_is_one_stderr_line(tiny_episode):
    import subprocess

    done = subprocess.run(_cli_process("select", str(tiny_episode), "q?", "-k", "abc"), capture_output=True,
                          text=True)
    assert done.returncode == 2 and done.stdout == "", done
    assert len(done.stderr.splitlines()) == 1, done.stderr
    assert done.stderr.startswith("error: Invalid value for '-k' / '--k': ") and done.stderr.endswith(
        " (see omnieqa select --help)\n"), done.stderr


# Patches `module.name` with a function that says "ready" on stdout and then blocks reading stdin, so the test sends
# SIGINT exactly while the command is inside that function.
_WAIT_FOR_SIGINT = """
import {module} as target
def wait_for_sigint(*args, **kwargs):
    print("ready", flush=True)
    sys.stdin.readline()
    raise AssertionError("stdin closed before the interrupt")
target.{name} = wait_for_sigint
"""


@pytest.mark.parametrize("command, patched, said", [
    # ingest keeps every episode it finished: a rerun resumes
    (["ingest", "{episode}", "--out", "{tmp}/out", "-q"], ("omnieqa.ingest", "assemble_sheet"),
     "interrupted; rerun to resume"),
    # project has nothing to resume
    (["project", "{episode}/00000.png", "--out", "{tmp}/out"], ("omnieqa.views", "frame_faces"), "interrupted"),
], ids=["ingest", "project"])
def test_ctrl_c_exits_130_saying_whether_a_rerun_resumes(command, patched, said, tiny_episode, tmp_path):
    import signal
    import subprocess

    args = [a.format(episode=tiny_episode, tmp=tmp_path) for a in command]
    prelude = _WAIT_FOR_SIGINT.format(module=patched[0], name=patched[1])
    with subprocess.Popen(_cli_process(*args, prelude=prelude), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True) as process:
        assert process.stdout.readline() == "ready\n", process.communicate()
        process.send_signal(signal.SIGINT)
        out, err = process.communicate()
    assert process.returncode == 130, (out, err)
    assert err.splitlines() == [said] and out == ""


def test_ctrl_c_while_select_builds_a_memory_says_rerun_to_resume(tiny_episode, tiny_siglip, tmp_path, monkeypatch):
    """The memory keeps the frames it encoded, so a rerun resumes; interrupted after it (while selecting),
    there is nothing to resume."""
    import omnieqa.memory_encode
    import omnieqa.pipeline

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    select = ["select", str(tiny_episode), "where is the bed?", "--model", f"siglip:local:{tiny_siglip}", "--cache",
              str(tmp_path / "c"), "--device", "cpu", "-q"]
    with monkeypatch.context() as patch:
        patch.setattr(omnieqa.memory_encode, "encode_frames", interrupt)
        result = runner.invoke(app, select)
    assert result.exit_code == 130 and result.stderr == "interrupted; rerun to resume\n", result.output
    with monkeypatch.context() as patch:
        patch.setattr(omnieqa.pipeline, "run_selector", interrupt)
        result = runner.invoke(app, select)
    assert result.exit_code == 130 and result.stderr == "interrupted\n", result.output
    assert runner.invoke(app, select).exit_code == 0


# Prints which heavy packages (and modules of work a select does only when asked: refinement, the report) the
# command imported (the last line of stderr, or the one before `then`'s).
_HEAVY = {"torch", "transformers", "cv2", "omnieqa.refine", "omnieqa.report"}
_REPORT_IMPORTS = f'print("imported:", *sorted({_HEAVY!r} & set(sys.modules)), file=sys.stderr)'


def _run_reporting_imports(*args: str, then: str = "") -> tuple[list[str], list[str], str]:
    """(heavy packages imported, stderr lines, stdout) of `omnieqa ARGS` in a fresh process, which must succeed;
    `then` is code run after the report."""
    import subprocess

    done = subprocess.run(_cli_process(*args, finally_=f"{_REPORT_IMPORTS}; {then}"), capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stderr
    lines = done.stderr.splitlines()
    report = next(line for line in reversed(lines) if line.startswith("imported:"))
    return report.split()[1:], lines, done.stdout


def test_commands_import_only_what_they_use(tiny_episode, tmp_path):
    """Every command imported transformers (to switch its progress bars off) before doing anything: the help
    and `project` import neither torch nor transformers, `select --model lite` on an existing memory no
    transformers, nor OpenCV (it decodes no frame), refinement or the report (an eager import at the top of a
    module on its way fails this); the bars stay off for a transformers imported later."""
    for args in (["--help"], ["select", "--help"], ["eval", "run", "--help"]):
        assert _run_reporting_imports(*args)[0] == [], args
    bars = "print('bars on:', __import__('transformers').utils.logging.is_progress_bar_enabled(), file=sys.stderr)"
    imported, lines, _ = _run_reporting_imports("project", str(tiny_episode / "00000.png"), "--out",
                                                str(tmp_path / "faces"), then=bars)
    assert imported == ["cv2"] and lines[-1] == "bars on: False"  # project decodes and resamples the frame
    select = ["select", str(tiny_episode), "where is the bed?", "--model", "lite", "--json", "-q"]
    built = runner.invoke(app, select)  # the memory, in the session's cache ($OMNIEQA_CACHE)
    assert built.exit_code == 0, built.output
    imported, _, out = _run_reporting_imports(*select)
    assert imported == ["torch"] and json.loads(out)["selected"] == json.loads(built.stdout)["selected"]
