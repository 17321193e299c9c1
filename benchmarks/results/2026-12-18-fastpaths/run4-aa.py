import sys, contextlib, random, statistics
sys.path.insert(0, 'benchmarks'); sys.argv = ['x']
import fast_paths as fp
fp.OFF["A/A: nothing off"] = contextlib.nullcontext
fp.RUNS["hopper"] = (fp.RUNS["hopper"][0], ["A/A: nothing off", "one-row running stats", "one-env collector"])
for row in fp.bench("hopper", 7, set(), random.Random(2)):
    print(row, flush=True)
