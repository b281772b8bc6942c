"""The command-line tools, each a thin module over library functions: `lerobot-maseil-adapt` (adapt),
`lerobot-maseil-segment` (segment), `lerobot-maseil-kitchen-convert` (kitchen_convert),
`lerobot-maseil-kitchen-record` (kitchen_record), `lerobot-maseil-pusht-record` (pusht_record),
`lerobot-maseil-toy-dataset` (toy_dataset). The experiments' commands (`python -m
lerobot_maseil.experiments.<name>`) live with the experiments."""
