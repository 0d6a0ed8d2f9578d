"""drsmc_jax.compile_cache: which folder the commands' compilation cache uses, and when none."""
import jax
import pytest

from drsmc_jax import compile_cache
from train import common


@pytest.fixture
def no_cache_dir():
    # the suite's own cache (conftest) is read once at the first compile; the setting is put back
    saved = jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_compilation_cache_dir", None)
    yield
    jax.config.update("jax_compilation_cache_dir", saved[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", saved[1])


def test_a_folder_already_set_wins(monkeypatch, tmp_path, no_cache_dir):
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "other"))
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "set"))
    assert compile_cache.enable(tmp_path / "default") == str(tmp_path / "set")
    assert not (tmp_path / "other").exists() and not (tmp_path / "default").exists()


def test_the_default_folder_is_taken_when_the_variable_names_none(monkeypatch, tmp_path, no_cache_dir):
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    assert compile_cache.enable(tmp_path / "default") == str(tmp_path / "default")
    assert (tmp_path / "default").is_dir()


def test_the_variable_picks_the_folder_or_turns_it_off(monkeypatch, tmp_path, no_cache_dir):
    monkeypatch.setenv(compile_cache.ENV, "off")
    assert compile_cache.enable(tmp_path / "default") is None and jax.config.jax_compilation_cache_dir is None
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "xla"))
    assert compile_cache.enable(tmp_path / "default") == str(tmp_path / "xla")
    assert (tmp_path / "xla").is_dir() and jax.config.jax_compilation_cache_dir == str(tmp_path / "xla")


def test_default_folder_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.default_dir() == tmp_path / "drsmc-jax" / "xla"


def test_an_unusable_folder_means_no_cache_and_a_note(monkeypatch, tmp_path, no_cache_dir, capsys):
    (tmp_path / "file").write_text("not a folder")
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "file" / "xla"))
    assert compile_cache.enable() is None and jax.config.jax_compilation_cache_dir is None
    assert "no compilation cache" in capsys.readouterr().out


def test_commands_enable_it_before_main(monkeypatch, tmp_path, no_cache_dir):
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "xla"))
    monkeypatch.delenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", raising=False)
    seen = []
    common.entry(lambda: seen.append((jax.config.jax_compilation_cache_dir,
                                      jax.config.jax_persistent_cache_min_compile_time_secs)))
    assert seen == [(str(tmp_path / "xla"), 0.0)]  # every program kept, small ones too


def test_jax_own_variable_keeps_its_say_on_what_is_kept(monkeypatch, tmp_path, no_cache_dir):
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "xla"))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2.5")
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.5)  # what JAX read from it
    assert compile_cache.enable(min_compile_secs=0.0) == str(tmp_path / "xla")
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 2.5


def test_commands_leave_jax_size_limit_off(monkeypatch, tmp_path, no_cache_dir):
    # JAX's limit locks the folder on every read and write (10 s timeout): off, prune keeps the size
    saved = jax.config.jax_compilation_cache_max_size
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "xla"))
    assert compile_cache.enable() == str(tmp_path / "xla")
    assert jax.config.jax_compilation_cache_max_size == saved == -1


def test_prune_drops_the_oldest_written_entries_first(tmp_path):
    import os
    for i, name in enumerate(["old", "mid", "new"]):
        (tmp_path / f"{name}-cache").write_bytes(b"x" * 100)
        (tmp_path / f"{name}-atime").write_bytes(b"t")
        os.utime(tmp_path / f"{name}-cache", (1000 + i, 1000 + i))
    (tmp_path / "notes.txt").write_bytes(b"y" * 1000)  # not an entry: neither counted nor deleted
    assert compile_cache.prune(tmp_path, max_bytes=300) == 0
    assert compile_cache.prune(tmp_path, max_bytes=250) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mid-atime", "mid-cache", "new-atime", "new-cache",
                                                          "notes.txt"]
    assert compile_cache.prune(tmp_path, max_bytes=0) == 2
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_enable_prunes_the_folder_it_takes(monkeypatch, tmp_path, no_cache_dir):
    folder = tmp_path / "xla"
    folder.mkdir()
    (folder / "a-cache").write_bytes(b"x" * 10)
    monkeypatch.setattr(compile_cache, "MAX_BYTES", 5)
    monkeypatch.setenv(compile_cache.ENV, str(folder))
    compile_cache.enable()
    assert not (folder / "a-cache").exists()
