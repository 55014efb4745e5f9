"""A worker for the store's concurrency tests: claims and "computes" every key it can.

``python -m tests.experiments.store_worker OUT KEYS SEED [--hang KEY]``: each computation leaves
a marker file ``OUT/computed/KEY.PID``; ``--hang KEY`` claims KEY and then sleeps forever (the
test kills it with SIGKILL).
"""

import random
import sys
import time
from pathlib import Path

from convitac.experiments.store import ResultStore

if __name__ == "__main__":
    out, n, seed = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    store = ResultStore(out)
    if "--hang" in sys.argv:
        key = sys.argv[sys.argv.index("--hang") + 1]
        assert store.try_claim(key)
        print("claimed", flush=True)
        time.sleep(3600)
    keys = [f"k{i:03d}" for i in range(n)]
    random.Random(seed).shuffle(keys)
    (out / "computed").mkdir(exist_ok=True)
    for key in keys:
        if key in store:
            continue
        with store.claimed(key) as mine:
            if not mine or key in store:
                continue
            (out / "computed" / f"{key}.{seed}").write_text("")
            time.sleep(0.01)
            store.put(key, {"value": int(key[1:]) ** 2})
