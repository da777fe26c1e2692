"""Fine-tune any seq2seq model on `summarize` with seqil's callbacks (the recipe: seqil.finetune).

python tasks/summarize/finetune.py --model t5-small --data PATH --method dagger --epochs 3
python tasks/summarize/finetune.py --help
"""

import sys

from seqil.finetune import main

if __name__ == "__main__":
    sys.exit(main(task="summarize"))
