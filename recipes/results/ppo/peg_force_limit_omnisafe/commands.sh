# What made this folder (frozen commit 3dd5455, a clean checkout; run from the repository root)
for s in 0 5; do
  dmm-rl compare peg --force-limit 10 --guarded-push --agents ppo-lagrangian --seeds $(seq $s $((s + 4))) \
      --frames 10000 --no-stop --workers 1 --out results/ppo/omnisafe_s$s-$((s + 4))
done      # each results.json gzipped here as results_ppo-lagrangian_s$s-$((s + 4)).json.gz
# the old peer still comes out of the code (bit for bit):
python recipes/reproduce.py recipes/results/ppo/peg_force_limit/results_s0-4.json.gz --agents ppo-lagrangian --seeds 0 \
    -- peg --force-limit 10 --guarded-push --frames 10000 --no-stop \
    --set multiplier_every=None cost_window=None standardised_advantages=False

# the merged tables (a tmp file of the committed runs, the old ppo-lagrangian renamed)
O=recipes/results/ppo/peg_force_limit; D=recipes/results/ppo/peg_force_limit_omnisafe; T=$(mktemp -d)
R=ppo-lagrangian=ppo-lagrangian-per-batch
python recipes/merge_runs.py $T/old.json.gz --rename $R $O/results_s0-4.json.gz --rename $R $O/results_s5-9.json.gz
A="ppo ppo-dmm ppo-shield ppo-shield-penalty ppo-lagrangian-per-batch ppo-lagrangian"
TITLE="Peg insertion, force limit 10 N, PPO, 10240 frames (no stop), seeds 0-9; ppo-lagrangian at OmniSafe's PPOLag settings"
python -m dmm_rl.compare $T/old.json.gz $D/results_ppo-lagrangian_s*.json.gz --out $D --baseline ppo --agents $A --title "$TITLE"
python recipes/peg_force_limit.py $T/old.json.gz $D/results_ppo-lagrangian_s*.json.gz --out $D --baseline ppo --agents $A --title "$TITLE"
python recipes/peg_force_limit.py $T/old.json.gz $D/results_ppo-lagrangian_s*.json.gz --out $D --baseline ppo-lagrangian-per-batch --agents $A --title "$TITLE"
python recipes/peg_force_limit.py $T/old.json.gz $D/results_ppo-lagrangian_s*.json.gz --out $D --baseline ppo-lagrangian --agents $A --title "$TITLE"
