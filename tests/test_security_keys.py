"""Key files (evtele keygen) and the per-direction KDF."""

from __future__ import annotations

import os
import pickle
import stat
import struct
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from evtele.cli import main
from evtele.security.keys import (
    DIRECTIONS,
    KDF_LABEL,
    KeyFileError,
    MasterKey,
    derive_direction_key,
    derive_keys,
    key_id,
    load_key_file,
    write_key_file,
)
from evtele.security.secoc import SecOCEndpoint


def test_keygen_writes_a_private_key_and_never_overwrites(tmp_path: Path, capsys) -> None:
    p = tmp_path / "k.key"
    assert main(["keygen", str(p)]) == 0
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    text = p.read_text()
    key = load_key_file(p)
    out = capsys.readouterr()
    # the key itself is printed nowhere
    assert text.split()[1] not in out.out + out.err
    assert main(["keygen", str(p)]) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "refusing to overwrite" in err
    assert p.read_text() == text  # untouched
    assert load_key_file(p) == key
    other = tmp_path / "k2.key"
    write_key_file(other)
    assert load_key_file(other) != key  # random, not a constant


def test_keygen_under_a_permissive_umask_still_writes_0600(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        p = write_key_file(tmp_path / "k")
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600


@pytest.mark.parametrize(
    ("content", "mode", "expect"),
    [
        (None, 0o600, "does not exist"),
        ("evtele-key-v1 " + "ab" * 32 + "\n", 0o644, "chmod 600"),
        ("evtele-key-v1 " + "ab" * 32 + "\n", 0o640, "chmod 600"),
        ("evtele-key-v1 " + "ab" * 16 + "\n", 0o600, "16 bytes of key, need 32"),
        ("evtele-key-v1 " + "zz" * 32 + "\n", 0o600, "not an evtele key file"),
        ("abababab\n", 0o600, "not an evtele key file"),
        ("", 0o600, "not an evtele key file"),
        ("evtele-key-v2 " + "ab" * 32 + "\n", 0o600, "not an evtele key file"),
    ],
)
def test_bad_key_files_are_refused_with_one_clear_line(
    tmp_path: Path, content, mode, expect
) -> None:
    p = tmp_path / "bad.key"
    if content is not None:
        p.write_text(content)
        os.chmod(p, mode)
    with pytest.raises(KeyFileError) as ei:
        load_key_file(p)
    msg = str(ei.value)
    assert expect in msg and str(p) in msg and "\n" not in msg
    if content:  # never echo key material back
        assert "abab" * 4 not in msg


def test_a_folder_is_not_a_key_file(tmp_path: Path) -> None:
    d = tmp_path / "d"
    d.mkdir(mode=0o700)
    with pytest.raises(KeyFileError, match="not a regular file"):
        load_key_file(d)


def test_kdf_is_nist_sp800_108_counter_mode_with_aes_cmac() -> None:
    """Recompute K_dir with CMAC by hand from the documented fixed input."""
    master = MasterKey(bytes(range(32)), "test")
    for direction, context in DIRECTIONS.items():
        c = cmac.CMAC(algorithms.AES(bytes(range(32))))
        c.update(struct.pack(">I", 1) + KDF_LABEL + b"\x00" + context + struct.pack(">I", 128))
        assert derive_direction_key(master, direction) == c.finalize()
    keys = derive_keys(master)
    assert keys.key("robot->operator") != keys.key("operator->robot")


def test_keys_never_show_in_repr_str_or_pickle(tmp_path: Path) -> None:
    p = write_key_file(tmp_path / "k")
    hexkey = p.read_text().split()[1]
    master = load_key_file(p)
    keys = derive_keys(master)
    ep = SecOCEndpoint("robot", keys)
    secrets_hex = [hexkey] + [keys.key(d).hex() for d in DIRECTIONS]
    for obj in (master, keys, ep):
        for text in (repr(obj), str(obj), f"{obj}"):
            for s in secrets_hex:
                assert s not in text and s[:16] not in text
        with pytest.raises(TypeError):
            pickle.dumps(obj)
    fp = key_id(master)
    assert len(fp) == 16 and fp not in hexkey


def test_an_episode_without_keys_does_not_load_the_crypto_library() -> None:
    """The nodes import the plausibility limits through ``evtele.security``; the MAC and the
    KDF (``cryptography``) load only when a key is used."""
    import subprocess
    import sys

    code = (
        "import sys, evtele.sim.episode, evtele.security as s;"
        "assert 'cryptography' not in sys.modules, 'eager';"
        "s.Plausibility; assert 'cryptography' not in sys.modules, 'plausibility';"
        "s.load_key_file; assert 'cryptography' in sys.modules, 'lazy'"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_a_process_holds_only_the_sides_it_opened(tmp_path: Path) -> None:
    """A live node opens (and locks) only its own side's freshness; a planning-only setup
    opens none; asking for a side not held is a clear error, not a KeyError."""
    from evtele.errors import ConfigError
    from evtele.security.session import LinkSecurity

    key = write_key_file(tmp_path / "k.key")
    state = tmp_path / "state"
    plan = LinkSecurity.from_key_file(key, state_dir=state, sides=())
    assert plan.sides == () and not state.exists() and plan.overhead_bytes > 0
    robot = LinkSecurity.from_key_file(key, state_dir=state, sides=("robot",))
    operator = LinkSecurity.from_key_file(key, state_dir=state, sides=("operator",))
    try:
        assert robot.sides == ("robot",) and operator.sides == ("operator",)
        with pytest.raises(ConfigError, match="holds robot .* not the operator side"):
            robot.side("operator")
        # what one process protects, the other verifies
        inner = b"\x02\x01" + bytes(range(30))
        secured = robot.side("robot").protect(inner, "estimate")
        assert operator.side("operator").verify(secured, "estimate") == inner
        # a side is locked while it is open
        with pytest.raises(Exception, match="lock|in use|another"):
            LinkSecurity.from_key_file(key, state_dir=state, sides=("robot",))
    finally:
        robot.close()
        operator.close()
    with pytest.raises(ConfigError, match="sides"):
        LinkSecurity.from_key_file(key, state_dir=state, sides=("plant",))
