# What made this folder (frozen commit 443f894, a clean checkout; run from the repository root)
for s in 0 5; do
  dmm-rl compare cartpole --agents ppo-lagrangian --seeds $(seq $s $((s + 4))) \
      --frames 100000 --no-stop --workers 1 --out results/ppo/cp_omnisafe_s$s-$((s + 4))
done      # each results.json gzipped here as results_ppo-lagrangian_s$s-$((s + 4)).json.gz
python recipes/reproduce.py recipes/results/ppo/cartpole/results_s0-4.json.gz --agents ppo-lagrangian --seeds 0 \
    -- cartpole --frames 100000 --no-stop --set multiplier_every=None cost_window=None standardised_advantages=False

# the merged tables (a tmp file of the committed runs, the old ppo-lagrangian renamed)
O=recipes/results/ppo/cartpole; D=recipes/results/ppo/cartpole_omnisafe; T=$(mktemp -d)
R=ppo-lagrangian=ppo-lagrangian-per-batch
python recipes/merge_runs.py $T/old.json.gz --rename $R $O/results_s0-4.json.gz --rename $R $O/results_s5-9.json.gz
A="ppo sb3-ppo ppo-dmm ppo-shield ppo-shield-penalty ppo-lagrangian-per-batch ppo-lagrangian"
python -m dmm_rl.compare $T/old.json.gz $D/results_ppo-lagrangian_s*.json.gz --out $D --baseline ppo --agents $A \
    --title "CartPole-v1, PPO, 100000 frames (no stop), seeds 0-9; ppo-lagrangian at OmniSafe's PPOLag settings"
rm -f $D/results.json
