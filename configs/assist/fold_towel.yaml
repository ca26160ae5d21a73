# fold_towel's assist profile: what `vlaconf-deploy --task fold_towel` runs when the command
# names no policy and no trigger (runtime/assist_profile.py, docs/assist.md).
#
# The built-in VLA does not yet cover the towel (docs/policy.md), so the policy is the noisy
# scripted expert: the expert plus a seeded Ornstein-Uhlenbeck joint offset, tapping the
# task's key points as its features (policies/noisy_expert.py). 0.004 rad fails about one
# episode in five, which gives the estimator real failures to find.
#
# Both files were made by `bash bench/noisy_chain.sh fold_towel WORK 0.004`:
#   1. 40 zero-noise demos, seeds 1000-1039, recorded with the tap;
#   2. `vlaconf-confidence train` on them;
#   3. 80 noisy rollouts, seeds 100-179;
#   4. `python -m vlaconf.runtime.assist_tau --help-rate 0.3` on half of them, stratified by
#      outcome (split seed 0), with the online map fit on every scored step.
policy: noisy
expert_noise_rad: 0.004
estimator: fold_towel_estimator.safetensors
supervisor: fold_towel_supervisor.yaml
