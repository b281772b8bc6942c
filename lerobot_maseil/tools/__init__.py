"""The command-line tools, each a thin module over library functions: `lerobot-maseil-adapt` (adapt),
`lerobot-maseil-segment` (segment), `lerobot-maseil-kitchen-convert` (kitchen_convert). The experiments'
commands (`python -m lerobot_maseil.experiments.<name>`) live with the experiments."""
