"""Every ``pneumohil`` command in the README and in ``docs/*.md`` runs as written.

Each indented code block of each of those files is a session in a fresh directory holding ``examples/``; its commands
run in order with the installed console script (a block whose commands stand alone is one
session a command).  The bus is private to the test run without
touching a command: python-can's own configuration (``CAN_INTERFACE``/``CAN_CHANNEL``/
``CAN_CONFIG``), which the commands take when they are given no bus.  A command ending in ``&``
runs in the background until ``kill %1`` (or the block's end); one that runs until interrupted
(a node) is interrupted after a few seconds and must stop cleanly.  The exit status a line's
comment promises (``exit status 3``) is the one expected, else 0.  A command with a placeholder
the reader fills in (``HOST``) is not run.  A test's id names the file and the line of its first
command (``docs/tables.md line 3``).  Every relative link of those files resolves, to a file and
to a heading where it names one."""
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: the files whose commands run: the README and every page of docs/, as paths from the root
DOCS = ["README.md"] + sorted(os.path.join("docs", f) for f in os.listdir(os.path.join(ROOT, "docs"))
                              if f.endswith(".md"))
PNEUMOHIL = os.path.join(os.path.dirname(sys.executable), "pneumohil")
#: commands that run until they are stopped: run this long, then SIGINT
RUNS_UNTIL_STOPPED = ("pneumohil plant", "pneumohil firmware")


def _try_af_can():
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (OSError, AttributeError):
        return False


HAS_AF_CAN = _try_af_can()


def _environment(cmd):
    """A command's leading ``NAME=value`` assignments (as a shell takes them: its environment)
    and the command without them."""
    env = {}
    m = re.match(r"((?:[A-Z][A-Z0-9_]*=\S*\s+)+)(.*)$", cmd)
    if not m:
        return env, cmd
    for a in m.group(1).split():
        name, _, value = a.partition("=")
        env[name] = value
    return env, m.group(2)


def _blocks(doc):
    """[(first line number, [(line number, command, comment)])] of the code blocks of ``doc`` (a
    path from the root)."""
    lines = open(os.path.join(ROOT, doc), encoding="utf-8").read().splitlines()
    blocks, cur, start = [], [], None
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("    ") and ln.strip():
            text = ln.strip()
            n = i + 1
            while text.endswith("\\") and i + 1 < len(lines):
                i += 1
                text = text[:-1] + " " + lines[i].strip()
            if start is None:
                start = n
            cur.append((n, text))
        elif not ln.strip() and cur:
            pass                       # a blank line inside a block
        else:
            if cur:
                blocks.append((start, cur))
            cur, start = [], None
        i += 1
    if cur:
        blocks.append((start, cur))
    out = []
    for start, cmds in blocks:
        runnable = []
        for n, text in cmds:
            cmd, _, comment = text.partition("  #")
            cmd = cmd.strip()
            if cmd.startswith(".venv/bin/"):
                cmd = cmd[len(".venv/bin/"):]
            bare = _environment(cmd)[1]
            if (bare.startswith("pneumohil ") or bare == "pneumohil" or cmd == "kill %1") and "HOST" not in cmd:
                runnable.append((n, cmd, comment))
        if runnable:
            out.append((start, runnable))
    return out


#: {file: its blocks}
BLOCKS = {doc: _blocks(doc) for doc in DOCS}

#: the options whose value is a file or directory a command writes
OUTPUTS = ("--out", "--log", "--plot", "--plot-dir", "--stats")


def _independent(cmds) -> bool:
    """Whether a block's commands stand alone: nothing in the background and no command reads
    what an earlier one wrote (a name given to an output option, or its stem: ``--out table``
    writes table.hex)."""
    written = []
    for _, cmd, _ in cmds:
        if cmd == "kill %1" or cmd.endswith("&"):
            return False
        argv = shlex.split(cmd)
        outs = {i + 1 for i, a in enumerate(argv) if a in OUTPUTS}
        for i, a in enumerate(argv):
            if i not in outs and not a.startswith("-") and any(a == w or a.startswith((w + ".", w + "/"))
                                                               for w in written):
                return False
        written += [argv[i] for i in sorted(outs) if i < len(argv)]
    return True


#: (file, first line, commands) of each session the test runs: an independent block's commands
#: each a session of its own (they then spread over the test workers), every other block whole
SESSIONS = [(doc, c[0], [c]) for doc in DOCS for _, cmds in BLOCKS[doc] if _independent(cmds) for c in cmds] + \
    [(doc, start, cmds) for doc in DOCS for start, cmds in BLOCKS[doc] if not _independent(cmds)]


def test_the_readme_and_the_docs_have_the_commands_this_test_runs():
    assert len(DOCS) > 5 and "docs/model.md" in DOCS, DOCS
    n = sum(len(c) for blocks in BLOCKS.values() for _, c in blocks)
    assert n >= 25, n
    assert sum(len(c) for _, c in BLOCKS["README.md"]) >= 8           # the commands to try
    assert not any("&&" in c for blocks in BLOCKS.values() for _, cs in blocks for _, c, _ in cs)
    assert len({(doc, start) for doc, start, _ in SESSIONS}) == len(SESSIONS)   # one id a session


def _slug(heading):
    """The anchor a heading gets (GitHub's rule: lower case, punctuation dropped, spaces to -)."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_relative_link_resolves_and_the_readme_links_every_page():
    anchors, links = {}, []
    for doc in DOCS:
        text = open(os.path.join(ROOT, doc), encoding="utf-8").read()
        prose = re.sub(r"```.*?```", "", text, flags=re.S)
        anchors[doc] = {_slug(h) for h in re.findall(r"^#+ (.*)$", prose, re.M)}
        links += [(doc, t) for t in re.findall(r"\]\(([^)\s]+)\)", prose)]
    bad = []
    for doc, target in links:
        if re.match(r"[a-z]+:", target):
            continue                                        # https:, mailto:: not a relative link
        path, _, frag = target.partition("#")
        to = os.path.normpath(os.path.join(os.path.dirname(doc), path)) if path else doc
        if not os.path.exists(os.path.join(ROOT, to)) or (frag and frag not in anchors.get(to, set())):
            bad.append(f"{doc}: ({target})")
    assert not bad, bad
    linked = {os.path.normpath(t) for d, t in links if d == "README.md"}
    assert set(DOCS[1:]) <= linked, set(DOCS[1:]) - linked


def _env(bus_cfg):
    env = dict(os.environ)
    env.update(CAN_INTERFACE="udp_multicast", CAN_CHANNEL=bus_cfg.channel,
               CAN_CONFIG='{"port": %d}' % bus_cfg.port, MPLBACKEND="Agg")
    return env


#: how long a node may take to open its bus (it logs "bus opened") [s]
UP_WITHIN = 90.0


def _until_up(p):
    """Read a node's stderr until it says its bus is open, it ends, or UP_WITHIN passes: (up, the
    lines read).  A node SIGINTed while still importing would end with a traceback, not stop."""
    import selectors
    import time
    lines, end = [], time.monotonic() + UP_WITHIN
    sel = selectors.DefaultSelector()
    sel.register(p.stderr, selectors.EVENT_READ)
    try:
        while time.monotonic() < end:
            if not sel.select(timeout=0.2):
                if p.poll() is not None:
                    return False, lines
                continue
            line = p.stderr.readline()
            if not line:
                return False, lines
            lines.append(line)
            if "bus opened" in line:
                return True, lines
        return False, lines
    finally:
        sel.unregister(p.stderr)


@pytest.mark.slow
@pytest.mark.parametrize("doc,start,cmds", SESSIONS, ids=[f"{d} line {s}" for d, s, _ in SESSIONS])
def test_every_readme_command_runs_as_written(doc, start, cmds, tmp_path, bus_cfg):
    shutil.copytree(os.path.join(ROOT, "examples"), tmp_path / "examples")
    env = _env(bus_cfg)
    background = []
    try:
        for n, cmd, comment in cmds:
            if cmd == "kill %1":
                p = background.pop(0)
                p.send_signal(signal.SIGINT)
                assert p.wait(20) in (0, 130), f"{doc} line {n}: the background command did not stop cleanly"
                continue
            assigned, cmd = _environment(cmd)
            env = dict(_env(bus_cfg), **assigned)
            bg = cmd.endswith("&")
            argv = shlex.split(cmd.rstrip("&").strip())
            argv[0] = PNEUMOHIL
            if bg:
                background.append(subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                                                   stderr=subprocess.PIPE, text=True))
                up, early = _until_up(background[-1])
                assert background[-1].poll() is None, "".join(early) + background[-1].stderr.read()
                assert up, f"{doc} line {n}: {cmd}: not up within {UP_WITHIN:g} s\n{''.join(early)}"
                continue
            m = re.search(r"exit status (\d+)", comment)
            want = int(m.group(1)) if m else 0
            if "--interface socketcan" in cmd and not HAS_AF_CAN:
                want = 3                   # the bus cannot be opened here: a clear error, status 3
            if cmd.startswith(RUNS_UNTIL_STOPPED) and "--flash" not in cmd:
                p = subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
                # up first (its bus opened: a loaded machine takes seconds to import numba), then
                # a few seconds of running before it is interrupted
                _, early = _until_up(p)
                try:
                    p.wait(4.0)
                    rc = p.returncode          # ended by itself (e.g. a job that went to FAULT)
                except subprocess.TimeoutExpired:
                    p.send_signal(signal.SIGINT)
                    rc = 0 if p.wait(20) in (0, 130) else p.returncode
                err = "".join(early) + p.stderr.read()
                # alone, without its peer, a controller's job ends in FAULT (input timeout): 1
                assert rc in (0, 1), f"{doc} line {n}: {cmd}: status {rc}\n{err[-2000:]}"
                assert "Traceback" not in err, err
                continue
            r = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
            timing = "--clock realtime" in cmd and r.returncode in (1, 3) and \
                re.search(r"WATCHDOG|overruns [1-9]|late [1-9]", r.stdout)
            # a realtime run on a loaded 2-core machine may miss its deadlines: it must still run
            # and say so (FAULT by the watchdog, late valve frames); lockstep runs may not
            assert r.returncode == want or timing, f"{doc} line {n}: {cmd}: status {r.returncode}, want {want}\n" \
                                                   f"{r.stdout[-1500:]}\n{r.stderr[-1500:]}"
            if "bench" in argv[:2] and "--interface" not in cmd and "--channel" not in cmd:
                assert bus_cfg.channel in r.stdout or bus_cfg.channel in r.stderr or "--json" in cmd, \
                    f"{doc} line {n}: the run was not on the test's private bus"
            assert "Traceback" not in r.stderr, r.stderr
            if want == 3 and "socketcan" in cmd:
                assert "cannot open the CAN bus" in r.stderr
            if r.returncode == 0:
                _check_outputs(f"{doc} line {n}", cmd, argv, r.stdout, tmp_path)
    finally:
        for p in background:
            p.kill()
            p.wait(10)


def _option(argv, name):
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return None


def _check_outputs(line, cmd, argv, stdout, cwd):
    """What a command that succeeded says it writes is there and is what it says: a plot a PNG
    (or the format its name says) of some size, a recording not empty, a table's four files, a
    --json document strict JSON with its schema."""
    import json
    where = f"{line}: {cmd}"
    plot = _option(argv, "--plot")
    if plot:
        data = (cwd / plot).read_bytes()
        assert len(data) > 5000, f"{where}: {plot} is {len(data)} bytes"
        if plot.endswith(".png"):
            assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{where}: {plot} is not a PNG"
    log = _option(argv, "--log")
    if log:
        assert (cwd / log).stat().st_size > 100, f"{where}: the recording {log} is (nearly) empty"
    if argv[1:3] == ["table", "generate"]:
        stem = _option(argv, "--out") or "table"
        for ext in ("bin", "hex", "csv", "json"):
            assert (cwd / f"{stem}.{ext}").stat().st_size > 0, f"{where}: {stem}.{ext} missing or empty"
    plot_dir = _option(argv, "--plot-dir")
    if plot_dir:
        assert any(f.suffix == ".png" for f in (cwd / plot_dir).iterdir()), f"{where}: no figure in {plot_dir}"
    if "--json" in argv:
        doc = json.loads(stdout)
        assert str(doc.get("schema", "")).startswith("pneumohil."), f"{where}: no schema"


#: (file, line, code) of every ```python block of the README and of docs/
SNIPPETS = [(doc, text[:m.start()].count("\n") + 1, m.group(1))
            for doc in DOCS for text in [open(os.path.join(ROOT, doc), encoding="utf-8").read()]
            for m in re.finditer(r"```python\n(.*?)```", text, re.S)]


def test_there_is_python_to_run():
    assert SNIPPETS


@pytest.mark.parametrize("doc,line,code", SNIPPETS, ids=[f"{d} line {n}" for d, n, _ in SNIPPETS])
def test_the_readmes_python_snippets_run(doc, line, code):
    """Every ```python block of the README and of docs/ runs as written."""
    exec(compile("\n" * line + code, doc, "exec"), {})
