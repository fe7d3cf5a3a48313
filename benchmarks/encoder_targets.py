"""Which encoder targets decode closer to the true volumes (issue #19, item 5)?

The encoder of stage 2 regresses one latent per training tuber. Two choices: the decoder's own training
embeddings (what ``corepp train-encoder --latents DECODER/train_latents`` uses), or latents re-optimised on
the complete training shapes with the decoder frozen (the paper's encoder targets, ``corepp reconstruct``).
The volume of each target's mesh (star mesher, the one decode path) against the tuber's true volume bounds
what an encoder regressing those targets can reach.

    corepp reconstruct --data TRAIN --split val --split-file SUBSET.json --decoder DECODER/decoder \\
        --out REOPT --iterations 200 --threads 2
    python benchmarks/encoder_targets.py --data TRAIN --decoder DECODER/decoder \\
        --embeddings DECODER/train_latents --reoptimised REOPT

It prints one line per tuber and the two volume RMSEs; it measures, it asserts nothing.
"""

from __future__ import annotations

import argparse

import numpy as np

from corepp import weights
from corepp.data import open_dataset
from corepp.decode import Decoding


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="the training recordings (ground_truth.csv gives the volumes)")
    p.add_argument("--decoder", required=True, help="decoder weights (path without .safetensors)")
    p.add_argument("--embeddings", required=True, help="the decoder's training latents (train-decoder's output)")
    p.add_argument("--reoptimised", required=True, help="corepp reconstruct's latents of (some of) those tubers")
    a = p.parse_args()
    (embeddings, _), (reoptimised, _) = weights.load_latents(a.embeddings), weights.load_latents(a.reoptimised)
    truth = {t.tuber_id: t.volume_ml for t in open_dataset(a.data).tubers(split="all")}
    ids = [i for i in reoptimised if i in embeddings and truth.get(i)]
    decoding = Decoding.load(a.decoder)
    true_ml, emb_ml, reo_ml = [], [], []
    for i in ids:
        e, r = decoding.decode_one(embeddings[i]).volume_ml, decoding.decode_one(reoptimised[i]).volume_ml
        true_ml.append(float(truth[i]))
        emb_ml.append(float("nan") if e is None else e)
        reo_ml.append(float("nan") if r is None else r)
        print(f"{i}  true {true_ml[-1]:7.1f} ml  embedding {emb_ml[-1]:7.1f}  re-optimised {reo_ml[-1]:7.1f}  "
              f"|latent difference| {np.linalg.norm(embeddings[i] - reoptimised[i]):.3f}")
    t = np.array(true_ml)
    for name, v in (("embeddings", np.array(emb_ml)), ("re-optimised", np.array(reo_ml))):
        err = v - t
        print(f"{name:>12}: volume RMSE {np.sqrt(np.nanmean(err ** 2)):.1f} ml, bias {np.nanmean(err):+.1f} ml "
              f"({np.isnan(err).sum()} failed) on {len(ids)} tubers, mean true volume {t.mean():.1f} ml")
    print(f"mean latent norm: embeddings {np.mean([np.linalg.norm(embeddings[i]) for i in ids]):.3f}, "
          f"re-optimised {np.mean([np.linalg.norm(reoptimised[i]) for i in ids]):.3f}")


if __name__ == "__main__":
    main()
