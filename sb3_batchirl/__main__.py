"""``python -m sb3_batchirl``."""

from sb3_batchirl.cli import main

main()
