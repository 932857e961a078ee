"""The box (issue 17): `gateway run` refuses a config, machine or calibration file others could change or swap.

The rule is gateway/filetrust.py's; the trusted uids are passed in, so the refused-owner cases run without root
(a trusted set that leaves out the files' real owner), and the real chown case runs only as root.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from gateway import cli
from gateway.calibration import FORMAT
from gateway.filetrust import entry_problem, path_problem, require_trusted, trusted_uids, UntrustedFile
from gateway.kinematics import geometry
from gateway.runtime import LOG_FILE_MODE, FrameLog

ME = trusted_uids()
OTHER_UID = 4242
IS_ROOT = os.geteuid() == 0
PACKAGED_MACHINE = Path(geometry.__file__).with_name(geometry.DEFAULT_MACHINE_FILE)


pytestmark = pytest.mark.usefixtures("restore_signals")      # gateway run installs SIGINT/SIGTERM handlers


@pytest.fixture
def box(tmp_path: Path) -> Path:
    """A directory only its owner can write (pytest's tmp_path is 0700 under a 0700 tree in sticky /tmp)."""
    d = tmp_path / "etc"
    d.mkdir(mode=0o755)
    d.chmod(0o755)
    return d


def _file(where: Path, mode: int = 0o644, text: str = "") -> Path:
    where.write_text(text, encoding="utf-8")
    where.chmod(mode)
    return where


def _stat(mode: int, uid: int = 0) -> os.stat_result:
    return os.stat_result((mode, 1, 1, 1, uid, 0, 0, 0, 0, 0))


# ---- one entry (pure, over stat results) ------------------------------------------------------------------

@pytest.mark.parametrize("mode, uid, expected", [
    (stat.S_IFREG | 0o644, 0, None),
    (stat.S_IFREG | 0o600, 1000, None),
    (stat.S_IFREG | 0o664, 0, "group-writable (mode 0664)"),
    (stat.S_IFREG | 0o646, 0, "world-writable (mode 0646)"),
    (stat.S_IFREG | 0o666, 0, "group- and world-writable (mode 0666)"),
    (stat.S_IFREG | 0o644, OTHER_UID, f"owned by uid {OTHER_UID}"),
    (stat.S_IFDIR | 0o777, 0, "world-writable (mode 0777) without the sticky bit"),
    (stat.S_IFDIR | 0o775, 0, "group-writable (mode 0775) without the sticky bit"),
    (stat.S_IFDIR | 0o1777, 0, None),                          # /tmp
    (stat.S_IFDIR | 0o1777, OTHER_UID, f"owned by uid {OTHER_UID}"),
    (stat.S_IFLNK | 0o777, 0, None),                           # a symlink's mode means nothing on Linux
    (stat.S_IFLNK | 0o777, OTHER_UID, f"owned by uid {OTHER_UID}"),
])
def test_entry_problem(mode, uid, expected):
    problem = entry_problem(_stat(mode, uid), frozenset({0, 1000}))
    assert (problem is None) if expected is None else (expected in problem)


# ---- whole paths --------------------------------------------------------------------------------------------

def test_own_0644_file_in_a_private_directory_is_accepted(box):
    assert path_problem(_file(box / "gateway.toml"), ME) is None


def test_pytests_tmp_path_files_are_accepted(tmp_path):
    """What the existing `gateway run` tests write: 0644 files in pytest's 0700 directories, under sticky /tmp."""
    assert path_problem(_file(tmp_path / "gateway.toml"), ME) is None


def test_root_owned_0644_file_is_accepted_by_any_user(box):
    """Root is always trusted: the unit's dynamic user reads /etc/lp19-gateway/gateway.toml, root:root 0644."""
    path = _file(box / "gateway.toml")
    root_only = lambda p: os.stat_result((*os.lstat(p)[:4], 0, *os.lstat(p)[5:]))   # every entry as root's
    assert path_problem(path, frozenset({0}), lstat=root_only) is None


@pytest.mark.parametrize("mode, what", [(0o664, "group-writable"), (0o646, "world-writable"),
                                        (0o666, "group- and world-writable")])
def test_writable_file_is_refused(box, mode, what):
    path = _file(box / "gateway.toml", mode)
    assert path_problem(path, ME) == f"the file is {what} (mode {mode:04o}): others can change it"


def test_file_of_another_owner_is_refused_by_the_trusted_set(box):
    """Without root: the trusted set leaves out the file's real owner, as a file of another user would be."""
    path = _file(box / "gateway.toml")
    own = os.lstat(path).st_uid
    lstat = lambda p: os.stat_result((*os.lstat(p)[:4], OTHER_UID if p == str(path) else own, *os.lstat(p)[5:]))
    problem = path_problem(path, frozenset({0, own}), lstat=lstat)
    assert problem is not None and problem.startswith(f"the file is owned by uid {OTHER_UID}, not by root")


@pytest.mark.skipif(not IS_ROOT, reason="os.chown to another user needs root")
def test_file_chowned_to_another_user_is_refused(box):
    path = _file(box / "gateway.toml")
    os.chown(path, OTHER_UID, -1)
    problem = path_problem(path, ME)
    assert problem is not None and f"owned by uid {OTHER_UID}" in problem


@pytest.mark.skipif(not IS_ROOT, reason="os.chown to another user needs root")
def test_directory_of_another_user_is_refused(box):
    sub = box / "theirs"
    sub.mkdir(mode=0o755)
    path = _file(sub / "gateway.toml")
    os.chown(sub, OTHER_UID, -1)
    assert path_problem(path, ME).startswith(f"its directory {sub} is owned by uid {OTHER_UID}")


@pytest.mark.parametrize("mode", [0o777, 0o775, 0o757])
def test_file_in_a_directory_others_can_write_is_refused(box, mode):
    path = _file(box / "gateway.toml")
    box.chmod(mode)
    problem = path_problem(path, ME)
    assert problem.startswith(f"its directory {box} is ") and "without the sticky bit" in problem


def test_writable_directory_further_up_is_refused(box):
    deep = box / "a" / "b"
    deep.mkdir(parents=True)
    path = _file(deep / "gateway.toml")
    (box / "a").chmod(0o777)
    assert path_problem(path, ME).startswith(f"its directory {box / 'a'} is group- and world-writable")


def test_own_file_in_a_sticky_world_writable_directory_is_accepted(box):
    """Like /tmp: only an entry's owner may rename or delete it there, and the file is the gateway user's."""
    path = _file(box / "gateway.toml")
    box.chmod(0o1777)
    assert path_problem(path, ME) is None


@pytest.mark.skipif(not IS_ROOT, reason="os.chown to another user needs root")
def test_another_users_file_in_a_sticky_directory_is_refused(box):
    path = _file(box / "gateway.toml")
    box.chmod(0o1777)
    os.chown(path, OTHER_UID, -1)
    assert f"owned by uid {OTHER_UID}" in path_problem(path, ME)


def test_symlink_to_a_writable_file_is_refused(box, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    target = _file(elsewhere / "real.toml", 0o666)
    link = box / "gateway.toml"
    link.symlink_to(target)
    assert path_problem(link, ME) == (f"its target {target} is group- and world-writable (mode 0666): "
                                      "others can change it")


def test_relative_symlink_into_a_writable_directory_is_refused(box, tmp_path):
    drop = tmp_path / "drop"
    drop.mkdir()
    _file(drop / "real.toml")
    drop.chmod(0o777)
    link = box / "gateway.toml"
    link.symlink_to(Path("..") / "drop" / "real.toml")
    assert path_problem(link, ME).startswith(f"its directory {drop} is group- and world-writable")


def test_symlink_to_a_trusted_file_is_accepted(box):
    _file(box / "real.toml")
    link = box / "gateway.toml"
    link.symlink_to("real.toml")
    assert path_problem(link, ME) is None


def test_symlink_in_a_sticky_directory_owned_by_another_is_refused(box):
    """In a sticky directory the link's owner may replace it: the link's owner is checked like a file's."""
    target = _file(box / "real.toml")
    link = box / "gateway.toml"
    link.symlink_to(target)
    own = os.lstat(link).st_uid
    lstat = lambda p: os.stat_result((*os.lstat(p)[:4], OTHER_UID if p == str(link) else own, *os.lstat(p)[5:]))
    assert path_problem(link, frozenset({0, own}), lstat=lstat).startswith(f"the symlink {link} is owned by uid")


def test_symlink_loop_is_refused(box):
    (box / "a").symlink_to("b")
    (box / "b").symlink_to("a")
    assert "symlinks" in path_problem(box / "a", ME)


def test_relative_path_is_checked_from_the_working_directory(box, monkeypatch):
    _file(box / "gateway.toml", 0o666)
    monkeypatch.chdir(box)
    assert path_problem("gateway.toml", ME).startswith("the file is group- and world-writable")
    assert path_problem("./sub/../gateway.toml", ME) is None                # sub does not exist: the loader says


def test_missing_file_is_left_to_the_loader(box):
    assert path_problem(box / "nope.toml", ME) is None


def test_require_trusted_raises_an_input_error_naming_the_file(box):
    path = _file(box / "gateway.toml", 0o666)
    with pytest.raises(UntrustedFile) as exc:
        require_trusted(path, ME)
    assert exc.value.exit_code == 2 and str(exc.value).startswith(f"{path}: refused: the file is")


def test_packaged_machine_file_is_trusted_as_the_package():
    """No --geometry and no machine_file: the packaged lp19.toml is not checked, even with nobody trusted."""
    require_trusted(None, frozenset())
    args = cli.build_parser().parse_args(["run"])
    cfg, machine = cli._checked_setup(args, frozenset())
    assert cfg.machine_file is None and machine.name


def test_packaged_machine_file_passes_the_check_in_this_install():
    assert PACKAGED_MACHINE.is_file() and path_problem(PACKAGED_MACHINE, ME) is None


# ---- gateway run: refused -> exit 2, one line, nothing on the bus -----------------------------------------


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(["run", "--duration", "0.1", "--quiet", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def _config(box: Path, channel: str, extra: str = "", mode: int = 0o644) -> Path:
    return _file(box / "gateway.toml", mode, f'{extra}[bus]\ninterface = "virtual"\nchannel = "{channel}"\n')


def _refused(capsys, listener, path: Path, what: str, *argv: str) -> None:
    code, out, err = _run(capsys, *argv)
    assert code == 2, err
    assert err.startswith(f"gateway run: error: {path}: refused: ") and what in err
    assert len(err.strip().splitlines()) == 1 and out == ""
    assert listener.recv(timeout=0.05) is None


def test_run_refuses_a_world_writable_config(capsys, box, channel, listener):
    cfg = _config(box, channel, mode=0o666)
    _refused(capsys, listener, cfg, "the file is group- and world-writable", "--config", str(cfg))


def test_run_refuses_a_config_in_a_writable_directory(capsys, box, channel, listener):
    cfg = _config(box, channel)
    box.chmod(0o777)
    _refused(capsys, listener, cfg, f"its directory {box} is group- and world-writable", "--config", str(cfg))


def test_run_refuses_a_group_writable_machine_file(capsys, box, channel, listener):
    machine = _file(box / "lp19.toml", 0o664, PACKAGED_MACHINE.read_text(encoding="utf-8"))
    cfg = _config(box, channel)
    _refused(capsys, listener, machine, "the file is group-writable", "--config", str(cfg),
             "--geometry", str(machine))


def test_run_refuses_a_machine_file_named_by_the_config(capsys, box, channel, listener):
    machine = _file(box / "lp19.toml", 0o646, PACKAGED_MACHINE.read_text(encoding="utf-8"))
    cfg = _config(box, channel, 'machine_file = "lp19.toml"\n')
    _refused(capsys, listener, machine, "the file is world-writable", "--config", str(cfg))


def test_run_refuses_a_symlinked_writable_calibration(capsys, box, tmp_path, channel, listener):
    target = _file(tmp_path / "calibration.toml", 0o666, f"format = {FORMAT}\n")
    link = box / "calibration.toml"
    link.symlink_to(target)
    cfg = _config(box, channel)
    _refused(capsys, listener, link, f"its target {target}", "--config", str(cfg), "--calibration", str(link))


def test_run_refuses_a_writable_calibration_named_by_the_config(capsys, box, channel, listener):
    calibration = _file(box / "calibration.toml", 0o666, f"format = {FORMAT}\n")
    cfg = _config(box, channel, 'calibration_file = "calibration.toml"\n')
    _refused(capsys, listener, calibration, "the file is", "--config", str(cfg))


def test_run_accepts_trusted_files_and_sends(capsys, box, channel, listener):
    """The control: the same files, 0644 in a private directory, start the gateway."""
    machine = _file(box / "lp19.toml", 0o644, PACKAGED_MACHINE.read_text(encoding="utf-8"))
    _file(box / "calibration.toml", 0o644, f"format = {FORMAT}\n")
    cfg = _config(box, channel, 'machine_file = "lp19.toml"\ncalibration_file = "calibration.toml"\n')
    code, _, err = _run(capsys, "--config", str(cfg), "--geometry", str(machine))
    assert code == 0, err
    assert listener.recv(timeout=0.05) is not None


def test_replay_does_not_check_file_trust(capsys, box):
    """Offline `replay` is a what-if tool: a writable config is its user's business (it sends nothing)."""
    cfg = _file(box / "gateway.toml", 0o666)
    code = cli.main(["replay", str(box / "missing.log"), "--config", str(cfg)])
    _, err = capsys.readouterr()
    assert code == 2 and "refused" not in err and "missing.log" in err


# ---- what the gateway writes is not world-readable ---------------------------------------------------------

def test_frame_log_is_not_world_readable(tmp_path):
    path = tmp_path / "frames.log"
    log = FrameLog(path, flush_s=0.0)
    log.write(0.0, 0x18FF0013, bytes(8), True, True)
    log.close()
    assert stat.S_IMODE(path.stat().st_mode) & ~LOG_FILE_MODE == 0
    assert not path.stat().st_mode & stat.S_IROTH


def test_frame_log_rotated_files_stay_restricted(tmp_path):
    path = tmp_path / "frames.log"
    log = FrameLog(path, max_bytes=200, keep=3, flush_s=0.0)
    for i in range(100):
        log.write(float(i), 0x18FF0013, bytes(8), True, True)
    log.close()
    assert log.rotations >= 1
    for p in tmp_path.glob("frames.log*"):
        assert not p.stat().st_mode & stat.S_IRWXO, p


def test_frame_log_never_loosens_a_stricter_mode(tmp_path):
    path = tmp_path / "frames.log"
    old = os.umask(0o077)
    try:
        FrameLog(path, flush_s=0.0).close()
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_run_writes_its_log_under_umask_0027_and_restores_the_umask(capsys, tmp_path, channel, listener):
    logs = tmp_path / "logs"
    logs.mkdir()
    before = os.umask(0o022)
    try:
        code, _, err = _run(capsys, "--interface", "virtual", "--channel", channel, "--log", str(logs / "f.log"))
        after = os.umask(0o022)
    finally:
        os.umask(before)
    assert code == 0, err
    assert after == 0o022
    assert stat.S_IMODE((logs / "f.log").stat().st_mode) == 0o640
    assert cli.RUN_UMASK == 0o027
