# What made this folder (frozen commit 443f894, a clean checkout; run from the repository root)
python recipes/peg_transition_log.py --out dmm_rl/experiments/data/peg_machine_transitions.csv   # the data (the same bytes at 27d8b78 and 443f894)
for s in 0 5; do
  dmm-rl compare peg --force-limit 10 --guarded-push --agents safety-critic-warm --seeds $(seq $s $((s + 4))) \
      --frames 5000 --no-stop --workers 1 --out results/peg/warm_td_s$s-$((s + 4))
done      # each results.json gzipped here as results_safety-critic-warm_s$s-$((s + 4)).json.gz
# the old fit still comes out of the code (every measure; the losses up to float rounding):
python recipes/reproduce.py recipes/results/peg_force_limit/results_s0-4.json.gz --agents safety-critic-warm --seeds 0 \
    -- peg --force-limit 10 --guarded-push --frames 5000 --no-stop --set initial_transitions=None

# the merged tables (a tmp file of the committed runs, renamed)
pick() {  # OLD NEW OUT IN...: only OLD's runs, renamed NEW
  python -c 'import gzip, json, sys
old, new, out, *ins = sys.argv[1:]; runs = []
for p in ins:
    d = json.loads(gzip.decompress(open(p, "rb").read()))
    runs += [dict(r, agent=new) for r in d["runs"] if r["agent"] == old]
gzip.open(out, "wt").write(json.dumps({"title": d["title"], "protocol": d["protocol"], "runs": runs}))' "$@"
}
O=recipes/results/peg_force_limit; S=recipes/results/shield/peg; D=recipes/results/peg_force_limit/warm_td; T=$(mktemp -d)
pick safety-critic-warm safety-critic-warm-points $T/old.json.gz $O/results_s0-4.json.gz $O/results_s5-9.json.gz
A="dqn dqn-cost dmm safety-critic dqn-lagrangian dmm-shield dmm-shield-penalty dmm-shield-warm safety-critic-warm-points safety-critic-warm"
TITLE="Peg insertion, force limit 10 N, 5000 frames (no stop), seeds 0-9; safety-critic-warm pretrained by TD on the logged transitions"
R="$S/results_s0-4.json.gz $S/results_s5-9.json.gz $T/old.json.gz $D/results_safety-critic-warm_s0-4.json.gz $D/results_safety-critic-warm_s5-9.json.gz"
python -m dmm_rl.compare $R --out $D --baseline dqn --agents $A --title "$TITLE"
for b in dqn safety-critic safety-critic-warm; do
  python recipes/peg_force_limit.py $R --out $D --baseline $b --agents $A --title "$TITLE"
done
rm -f $D/results.json
