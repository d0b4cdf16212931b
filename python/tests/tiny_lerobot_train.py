"""`lerobot-train` for a tiny π0.5: LeRobot builds π0.5 from the hub's PaliGemma and Gemma configs
and tokenizer, which this machine cannot reach, so the stand-ins the tiny fixtures are made with
(tools/make_lerobot_fixtures.py: shrunken Gemma variants, a local tokenizer) go in first, as
lerobot_native.py puts them in for LeRobot's own π0.5. `FLASHVLA_TEST_TOKENIZER` names the
tokenizer and `FLASHVLA_TEST_PI05_HEADS` the query heads (LeRobot's joint training forward
assumes π0.5's 8). Everything after is lerobot-train's.

    python tiny_lerobot_train.py <lerobot-train arguments>
    python tiny_lerobot_train.py --make-init DIR   # a tiny π0.5 made and saved by LeRobot
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import lerobot_native  # noqa: E402

gen = lerobot_native._generator()
heads = int(os.environ.get("FLASHVLA_TEST_PI05_HEADS", "8"))
gen.PI05_VLM = {**gen.PI05_VLM, "num_heads": heads}
gen.PI05_EXPERT = {**gen.PI05_EXPERT, "num_heads": heads}

if __name__ == "__main__":
    if sys.argv[1:2] == ["--make-init"]:
        gen._pi05(sys.argv[2])  # config, random weights, processors, flashvla.json, tokenizer.json
        sys.exit(0)
    gen._tiny_pi05_factories()
    lerobot_native._use_tokenizer(os.environ["FLASHVLA_TEST_TOKENIZER"])
    from lerobot.scripts.lerobot_train import main

    main()
