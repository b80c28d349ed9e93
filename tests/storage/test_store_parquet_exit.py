"""Reading Parquet payloads must not crash the interpreter at exit.

`nvsgrasp report` aborted in about 1 run of 10 with "terminate called without an active exception"
(SIGABRT, exit status 134) after it had written everything. The core dump showed a pyarrow worker
thread releasing a Parquet fragment that wrapped a Python file object (``io.BytesIO``): releasing
it needs the GIL, which a thread cannot take once the interpreter is finalizing, so the thread
exits and the C++ runtime terminates the process. Reading from pyarrow's own buffer reader made it
rarer, but a buffer over the Python ``bytes`` is a Python object too: under two busy xdist workers 1
of these 40 readers still aborted in one `make check` run (24 Dec 2026). The codec now copies the bytes
into a buffer Arrow owns, so no Python object is behind the fragment. The crash is a race, so the
test runs a short reader many times: before the first fix it aborted in 2 of 30 runs of a similar
script. Forking the readers from one interpreter (cheaper) aborts on its own, so each is a new one.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from storage import codecs

ROOT = Path(__file__).resolve().parents[2]

READER = """
import sys
from pathlib import Path
from storage import codecs
data = Path(sys.argv[1]).read_bytes()
tables = [codecs.decode_table(data, sys.argv[1]) for _ in range(60)]
"""


@pytest.mark.slow  # 40 interpreters (tests/conftest.py hands it out early)
def test_decoding_tables_then_exiting_never_aborts(tmp_path):
    # The size of a detect stage's grasps.parquet (~5,000 grasps x 20 columns): small tables rarely abort.
    rng = np.random.default_rng(0)
    df = pd.DataFrame({f"c{i}": rng.random(5000) for i in range(20)}).assign(view_kind=["real", "novel"] * 2500)
    f = tmp_path / "t.parquet"
    f.write_bytes(codecs.encode_table(df))
    pd.testing.assert_frame_equal(codecs.decode_table(f.read_bytes(), str(f)), df)
    codes = [subprocess.run([sys.executable, "-c", READER, str(f)], cwd=ROOT, capture_output=True, check=False).returncode
             for _ in range(40)]
    assert codes == [0] * 40, f"reader exit statuses: {sorted(set(codes))} ({sum(c != 0 for c in codes)} of 40 failed)"
