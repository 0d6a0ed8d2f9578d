"""The TOML configs are the one source of every default (tools/find_defaults.py)."""
import importlib.util
import pathlib


def test_no_default_in_code_for_a_setting_the_toml_sets(capsys):
    path = pathlib.Path(__file__).resolve().parents[1] / "tools" / "find_defaults.py"
    spec = importlib.util.spec_from_file_location("find_defaults", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main() == 0, capsys.readouterr().out
    # and the checker does find one when there is one
    src = "class W:\n    l2: float = 10.0\n\ndef f(seed=3):\n    pass\n"
    tmp = pathlib.Path(mod.ROOT) / "drsmc_jax" / "_probe_defaults.py"
    try:
        tmp.write_text(src)
        assert mod.main() == 1
        out = capsys.readouterr().out
        assert "W.l2 = 10.0" in out and "f(seed=3)" in out
    finally:
        tmp.unlink()
