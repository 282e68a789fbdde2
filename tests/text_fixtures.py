"""An offline stand-in for the text modality's hub encoder: a tiny T5 and a tokenizer trained in-process."""

from __future__ import annotations

import json
from pathlib import Path

import torch

TINY_WIDTH = 32
EOS_ID = 1


def g1_moves_captions(g1_moves_dir: Path) -> list[str]:
    clips = json.loads((g1_moves_dir / "captions.json").read_text())
    return [caption for clip in clips.values() for caption in clip["captions"]]


def build_tiny_t5(directory: Path, captions: list[str], width: int = TINY_WIDTH) -> Path:
    """Save a tiny T5 encoder and a T5-style Unigram tokenizer (trained on ``captions``) like a hub snapshot.

    ``width``: its d_model (768 stands in for t5-base's token width, as official checkpoints need).
    """
    from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast, T5Config, T5EncoderModel

    unigram = Tokenizer(models.Unigram())
    unigram.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    unigram.pre_tokenizer = pre_tokenizers.Metaspace()
    unigram.decoder = decoders.Metaspace()
    trainer = trainers.UnigramTrainer(vocab_size=200, special_tokens=["<pad>", "</s>", "<unk>"], unk_token="<unk>")
    unigram.train_from_iterator(captions, trainer=trainer)
    # Like T5: every sequence ends with </s>.
    unigram.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", EOS_ID)])
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=unigram, pad_token="<pad>", eos_token="</s>", unk_token="<unk>"
    )
    assert tokenizer.pad_token_id == 0 and tokenizer.eos_token_id == EOS_ID

    directory.mkdir(parents=True, exist_ok=True)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        config = T5Config(
            vocab_size=len(tokenizer), d_model=width, d_kv=8, d_ff=64, num_layers=2, num_heads=4,
            pad_token_id=0, eos_token_id=EOS_ID, decoder_start_token_id=0,
        )
        T5EncoderModel(config).save_pretrained(directory)
    tokenizer.save_pretrained(directory)
    return directory
