#!/usr/bin/env bash
# The mixed form's blocked shell product (f0b2074) against the commit before it (fc7c69a):
# bubble_rise at spacing 0.01, 10 steps, native CG and the default, one `mphflow bench` per
# binary, alternating, twice. Run alone (check `uptime`). Writes /tmp/b15/{old,new}_{1,2}.md.
# Usage: blocked_product.sh OLD_BINARY NEW_BINARY
set -euo pipefail
old=$1 new=$2
cases="$(cd "$(dirname "$0")" && pwd)/../../../cases"
mkdir -p /tmp/b15
uptime > /tmp/b15/load.txt
for i in 1 2; do
  for v in old new; do
    bin=$old; [ $v = new ] && bin=$new
    "$bin" bench "$cases/bubble_rise.toml" --set spacing=0.01 --steps 10 --strategy native \
      --strategy 'default=' --csv /tmp/b15/${v}_$i.csv > /tmp/b15/${v}_$i.md 2>&1
  done
done
uptime >> /tmp/b15/load.txt
