"""Every `python -m fast...` command's ``--help`` and argparse errors, as a new user meets them.

* a required option shows no ``(default: None)``, nor does any option whose default is "nothing";
* no shown default is a path of this machine (the home folder, the cache folder);
* `fast.reconstruct`'s description names all four ``--flow`` sources; ``--dtype`` and
  `fast.data.sequences`' ``--shape``, ``--motion``, ``--seed`` have help and a shown default;
* an argparse error (an unknown option, a missing required one, a bad choice) is one line on
  stderr, ``<prog>: error: ...``, exit status 2: no usage block.
"""
from __future__ import annotations

import re

import pytest

from fast import evaluate, reconstruct, train
from fast.data import datasets, prepare_ft3d, prepare_kitti, sequences, synthetic

CLIS = {
    "python -m fast.train": train.main,
    "python -m fast.evaluate": evaluate.main,
    "python -m fast.reconstruct": reconstruct.main,
    "python -m fast.data": datasets.main,
    "python -m fast.data.sequences": sequences.main,
    "python -m fast.data.synthetic": synthetic.main,
    "python -m fast.data.prepare_kitti": prepare_kitti.main,
    "python -m fast.data.prepare_ft3d": prepare_ft3d.main,
}


@pytest.fixture(autouse=True)
def _this_machine(tmp_path, monkeypatch):
    """A home and a cache folder of this test's own, to look for in the help; wide lines."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("COLUMNS", "250")


def run(main, argv, capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    captured = capsys.readouterr()
    return exc.value.code, captured.out, captured.err


def help_text(main, capsys) -> str:
    code, out, _ = run(main, ["--help"], capsys)
    assert code == 0
    return out


def option_help(text: str, option: str) -> str:
    """The help of `option` (its block in ``--help``), whitespace joined."""
    m = re.search(rf"^  {re.escape(option)}\b(.*?)(?=^  -|^\S|\Z)", text, re.S | re.M)
    assert m, f"{option} not in the help"
    return " ".join(m.group(1).split())


#: a default printed as Python's None (or JSON's null), however it is spelled: argparse's "(default: None)",
#: a hand-written "(default None)", "default=None", "defaults to None", "[Default: None]"; the English
#: word ("default: none", explained in the help as what no value means) is not one
NONE_DEFAULT = re.compile(r"\b[Dd]efaults?(?: to| is)?\s*[:=]?\s*['\"]?(?:None|null)\b")


def test_the_none_default_pattern_catches_every_spelling():
    for shown in ("(default: None)", "(default None)", "default=None", "defaults to None", "[Default: None]",
                  "(default: 'None')", "(default is None)", "(default: null)"):
        assert NONE_DEFAULT.search(f"--x X  the thing {shown}"), shown
    for fine in ("(default 0)", "(default: none)", "(default: 8)", "None of the above (default 3)"):
        assert not NONE_DEFAULT.search(f"--x X  {fine}"), fine


@pytest.mark.parametrize("prog", CLIS)
def test_help_shows_no_none_default_and_no_machine_path(prog, tmp_path, capsys):
    text = help_text(CLIS[prog], capsys)
    assert prog in text
    shown = NONE_DEFAULT.search(" ".join(text.split()))
    assert shown is None, (prog, shown and shown.group(0))
    for path in (str(tmp_path), "/root/", "/home/"):
        assert path not in text, (prog, path)


def test_required_options_show_no_default(capsys):
    text = help_text(evaluate.main, capsys)
    assert "default" not in option_help(text, "--data")
    assert "(default: 8)" in option_help(text, "--batch-size")        # an optional one still shows its default
    text = help_text(reconstruct.main, capsys)
    assert "default" not in option_help(text, "--flow") and "default" not in option_help(text, "--out")


def test_data_cache_dir_default_is_described_not_this_machines(capsys):
    h = option_help(help_text(datasets.main, capsys), "--cache-dir")
    assert "$XDG_CACHE_HOME/flownet3dpp/normals" in h and "~/.cache/flownet3dpp/normals" in h


def test_reconstruct_description_lists_the_four_flow_sources(capsys):
    text = help_text(reconstruct.main, capsys)
    description = text.split("\n\n")[1]                               # after the usage block
    for source in ("none", "zero", "model", "oracle"):
        assert source in description, source
    h = option_help(text, "--dtype")
    assert "precision" in h and "default float32" in h


@pytest.mark.parametrize("option, default", [("--shape", "arm"), ("--motion", "bend"), ("--seed", "0")])
def test_sequences_options_have_help_and_defaults(option, default, capsys):
    text = help_text(sequences.main, capsys)
    block = option_help(text, option)
    assert f"(default {default})" in block and len(block) > 30, block


ERRORS = [
    (prog, ["--no-such-option"]) for prog in CLIS
] + [
    ("python -m fast.evaluate", ["flownet3dpp-xyz"]),                      # --data missing
    ("python -m fast.reconstruct", ["some/folder", "--out", "x"]),          # --flow missing
    ("python -m fast.reconstruct", ["some/folder", "--flow", "magic", "--out", "x"]),
    ("python -m fast.data.sequences", ["out", "--shape", "cube"]),
    ("python -m fast.train", ["--epochs", "many"]),
]


@pytest.mark.parametrize("prog, argv", ERRORS)
def test_argparse_errors_are_one_line(prog, argv, capsys):
    code, out, err = run(CLIS[prog], argv, capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and out == ""
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    assert "usage:" not in err
