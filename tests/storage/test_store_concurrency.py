"""Two processes writing the same artifact at once (docs/storage.md)."""

import subprocess
import sys
import textwrap

from storage import ArtifactStore

KEY = "00112233445566aa"

WRITER = textwrap.dedent("""
    import os, sys
    from storage import ArtifactStore
    store = ArtifactStore(sys.argv[1])
    tag = sys.argv[2].encode()
    for i in range(40):
        # different bytes per writer: a mixed artifact would fail its sha256 check
        payload = tag * (5000 + i)
        ref = store.save("splat", "0001", KEY, {"splat.npz": payload, "b.parquet": tag * 10}, {"i": i})
        st = store.check("splat", "0001", KEY)
        if st.state != "valid":
            print("INVALID", st.problem); sys.exit(1)
    print("ok")
""").replace("KEY", repr(KEY))


def test_two_processes_write_the_same_artifact(tmp_path):
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path), tag], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for tag in ("A", "B")]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, (out, err)
        assert out.strip() == "ok"
    store = ArtifactStore(tmp_path)
    assert store.check("splat", "0001", KEY).state == "valid"
    ref = store.ref("splat", "0001", KEY)
    data = store.read_bytes(ref, "splat.npz")
    tag = data[:1]
    assert set(data) == {tag[0]} and store.read_bytes(ref, "b.parquet") == tag * 10
    stage_dir = tmp_path / "scenes" / "0001" / "splat"
    assert [p.name for p in stage_dir.iterdir()] == [KEY]  # no temp or trash folders left
