"""Stage one end to end: the steps composed over each episode, run by a thin executor into the store.

```
config.py    AnnotateConfig (frozen) and the named presets ("tiny", "default")
plan.py      which episodes a run does: --episodes START:STOP, --shard RANK/WORLD, what is already done
dataset.py   the dataset a run reads (a LeRobot v3 root, or a bag/MCAP converted into DIR/dataset)
step.py      the Step protocol and the work item (the steps live in their stage folders)
build.py     the models loaded and the list of steps: subtasks -> grounding (boxes, masks) -> teacher
cache.py     step outputs on disk, keyed by (step, version, config hash) and the hash of their inputs
annotator.py one episode through the steps: decoded frames in, store rows and object tokens out
executors.py local (decode prefetched on a thread) and Ray Data (an actor pool, models loaded per actor)
journal.py   the store's journal made safe for several writers, repaired after a kill, canonical at the end
summary.py   annotate_summary.json, the per-stage rates of the progress display
dryrun.py    --dry-run: calls, GPU-hours per stage on a named GPU, store size
output.py    the --out folder: what it may hold, --overwrite, undoing bad input, opening the store writer
run.py       run(config): plan, execute, verify, summarise
```
Nothing here is imported by `train/`; the steps never import the executors' engines.
"""
