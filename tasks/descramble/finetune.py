"""Fine-tune any seq2seq model on `descramble` with seqil's callbacks (the recipe: seqil.finetune).

python tasks/descramble/finetune.py --model t5-small --data PATH --method dagger --epochs 3
python tasks/descramble/finetune.py --help
"""

import sys

from seqil.finetune import main

if __name__ == "__main__":
    sys.exit(main(task="descramble"))
