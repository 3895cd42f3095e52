#!/usr/bin/env bash
# `+experiment=paper device=cuda` for a fixed time on one GPU, then its agent-steps/s (the run's
# checkpoint counters: frames x agents / train time) and its loss curve (the run's CSV logs), in
# under 10 minutes with the default --seconds 300.
#
#   bash benchmarks/device_train.sh [--seconds N] [--out DIR] [--cpu-smoke] [-- extra Hydra overrides]
#
# Installs nothing and needs no network: it runs the project from this checkout (src/ on PYTHONPATH,
# conf/ beside it) with an interpreter that already has the pinned dependencies (torch, torchrl,
# tensordict, hydra, ...): $PYTHON if set, else the repo's .venv/bin/python (a carried .venv
# works as long as its base interpreter exists on that machine), else python3. A missing
# dependency or no CUDA device fails at once with one line and exit status 2 or 3.
# --cpu-smoke: the same path on the CPU with a tiny run (a few seconds, small batches), to test
# the script where there is no GPU; its figures mean nothing.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SECONDS_TRAIN=300
OUT_DIR=""
SMOKE=0
EXTRA=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --seconds) SECONDS_TRAIN="${2:?--seconds needs a value}"; shift 2 ;;
    --out) OUT_DIR="${2:?--out needs a folder}"; shift 2 ;;
    --cpu-smoke) SMOKE=1; shift ;;
    --) shift; EXTRA=("$@"); break ;;
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    *) echo "device_train.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
if ! [[ "$SECONDS_TRAIN" =~ ^[0-9]+$ ]] || [[ "$SECONDS_TRAIN" -lt 1 ]]; then
  echo "device_train.sh: --seconds must be a positive integer, got $SECONDS_TRAIN" >&2
  exit 2
fi

if [[ -n "${PYTHON:-}" ]]; then
  PY="$PYTHON"
elif "$ROOT/.venv/bin/python" -c "" 2>/dev/null; then
  PY="$ROOT/.venv/bin/python"
else
  PY="python3"
fi
export PYTHONPATH="$ROOT/src${PYTHONPATH:+:$PYTHONPATH}"
cd "$ROOT"
if ! missing="$("$PY" - <<'EOF' 2>&1
import importlib.util
names = ["torch", "torchrl", "tensordict", "hydra", "omegaconf", "numpy", "scipy", "tqdm", "helsa_torchrl"]
gone = [n for n in names if importlib.util.find_spec(n) is None]
if gone:
    raise SystemExit(" ".join(gone))
EOF
)"; then
  echo "device_train.sh: $PY lacks $missing (this script installs nothing: use the repo's .venv or pip install -e . first)" >&2
  exit 2
fi

if [[ "$SMOKE" == 1 ]]; then
  DEVICE=cpu
  # one short iteration of two instances; every iteration logged
  SETTINGS=(device=cpu max_train_time_s=1 num_envs=2 algorithm.lower.frames_per_batch=512
            algorithm.lower.minibatch_size=512 log_interval=512)
else
  DEVICE=cuda
  if ! gpu="$("$PY" -c 'import torch; assert torch.cuda.is_available(); print(torch.cuda.get_device_name(0))' 2>/dev/null)"; then
    cuda="$("$PY" -c 'import torch; print(torch.__version__, "built for CUDA", torch.version.cuda)' 2>&1 | tail -1)"
    echo "device_train.sh: no CUDA GPU visible to torch ($cuda); use --cpu-smoke to test the script on a CPU" >&2
    exit 3
  fi
  echo "GPU: $gpu"
  SETTINGS=(device=cuda "max_train_time_s=$SECONDS_TRAIN")
fi

RUN="${OUT_DIR:-$(mktemp -d)}"
mkdir -p "$RUN"
RUN="$(cd "$RUN" && pwd)"
echo "python: $PY; run folder: $RUN"
# the cap stops training after the iteration that crosses it; the timeout only guards a hung run
LIMIT=$((SECONDS_TRAIN + 240))
set +e
timeout "$LIMIT" "$PY" -m helsa_torchrl.train +experiment=paper "${SETTINGS[@]}" eval_after_train=false \
  total_frames=1000000000 checkpoint_interval=0 logger=csv "out_dir=$RUN/run" "hydra.run.dir=$RUN/hydra" \
  "${EXTRA[@]}" >"$RUN/train.log" 2>&1
status=$?
set -e
if [[ $status -ne 0 ]]; then
  echo "device_train.sh: training failed (exit $status); the end of $RUN/train.log:" >&2
  tail -n 20 "$RUN/train.log" | tr '\r' '\n' | tail -n 20 >&2
  exit 1
fi

"$PY" - "$RUN/run" "$DEVICE" <<'EOF'
import sys
from helsa_torchrl.checkpoints import checkpoint_info
from helsa_torchrl.plot import read_scalars

run, device = sys.argv[1], sys.argv[2]
info = checkpoint_info(f"{run}/last.pt")
c, cfg = info["counters"], info["config"]
agents, train_s = int(cfg["env"]["num_agents"]), c["train_ms"] / 1000.0
print(
    f"device {device}, num_envs {cfg['num_envs']}, frames_per_batch {cfg['algorithm']['lower']['frames_per_batch']}: "
    f"{c['frames']} frames x {agents} agents in {train_s:.1f} s of training = "
    f"{c['frames'] * agents / max(train_s, 1e-9):.0f} agent-steps/s "
    f"({c['lower_updates']} COMA updates, {c['upper_updates']} IQL updates, {c['iterations']} iterations)"
)
lower = read_scalars(run).get("lower", {})
cols = [k for k in ("loss_critic", "loss_actor", "entropy", "episode_success", "conflict_rate") if k in lower]
print("loss curve (lower level, one row per logged iteration):")
print("frames".rjust(10) + "".join(k.rjust(17) for k in cols))
for i, step in enumerate(lower[cols[0]][:, 0] if cols else []):
    print(f"{int(step):10d}" + "".join(f"{lower[k][i, 1]:17.4f}" if i < len(lower[k]) else " " * 17 for k in cols))
EOF
if "$PY" -c "import matplotlib" 2>/dev/null; then
  "$PY" -m helsa_torchrl.plot "$RUN/run" | sed 's/^/figure: /'
fi
