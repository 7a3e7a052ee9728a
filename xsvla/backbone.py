"""The SmolVLM backbone and its processor, from a hub id, a local folder or a named tiny geometry (no network).

Shared by both stages: csd.py trains the whole SmolVLMForConditionalGeneration (LM head included) as the CSD
student; model.py cuts its text model to `num_vlm_layers` and builds the policy around it (paper Fig. 2).
  paper   SmolVLM2-256M-Video-Instruct (PAPER_VLM): `from_pretrained`; with pretrained=False the hub config's
          geometry (SMOLVLM2_256M) with random weights and the hub's processor where it can be had (hub or cache),
          else a stand-in (`build_standin_tokenizer`): SmolVLM2's vocabulary size (49,280) and special tokens at
          their real ids, a byte-level BPE trained here, announced by one printed line whenever it is built or
          loaded. Its token ids mean nothing, its shapes everything: the paper geometry runs end to end offline.
          A local folder with pretrained=False: random weights from its config.json, its own saved processor.
  tiny    TINY_GEOMETRIES (tiny, tiny64, tiny64w, ...): random init at CPU size, with a byte-level BPE tokenizer
          trained here on the tabletop vocabulary (plus any extra corpus, e.g. the CSD prompts) and SmolVLM's
          special tokens, and a SmolVLMProcessor assembled from local parts.
Run: `python -m pytest tests/test_model.py -k "tiny or stand_in"`.
"""
import json
from pathlib import Path

import torch
from transformers import (AutoTokenizer, PreTrainedTokenizerFast, SmolVLMConfig, SmolVLMForConditionalGeneration,
                          SmolVLMProcessor, processing_utils)
from transformers.models.smolvlm.image_processing_pil_smolvlm import SmolVLMImageProcessorPil
from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor
from transformers.video_processing_utils import VideoProcessorMixin

# transformers 5.27 exports VideoProcessorMixin only when torchvision is installed, yet SmolVLMProcessor's type
# check looks it up on the module object processing_utils holds; exposing it there lets the processor be built
# on this torchvision-free stack (a no-op where torchvision is installed).
if not hasattr(processing_utils.transformers_module, "VideoProcessorMixin"):
    processing_utils.transformers_module.VideoProcessorMixin = VideoProcessorMixin

PAPER_VLM = "HuggingFaceTB/SmolVLM2-256M-Video-Instruct"
SMOLVLM2_256M = dict(  # the hub config.json's geometry, so `pretrained=False` builds it with no download
    text_config=dict(model_type="llama", hidden_size=576, intermediate_size=1536, num_hidden_layers=30,
                     num_attention_heads=9, num_key_value_heads=3, head_dim=64, vocab_size=49280, rms_norm_eps=1e-5,
                     rope_theta=100000.0, max_position_embeddings=8192, pad_token_id=2, tie_word_embeddings=False),
    vision_config=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                       image_size=512, patch_size=16),
    scale_factor=4, image_token_id=49190, tie_word_embeddings=False)
TINY_VOCAB = 1024  # fixed, so every tiny tokenizer (any extra corpus) fits the same embedding table
TINY_VLM = dict(  # trains on a 2-core CPU; 16 image tokens per 128 px camera (8x8 patches, pixel shuffle 2)
    text_config=dict(model_type="llama", hidden_size=128, intermediate_size=384, num_hidden_layers=4,
                     num_attention_heads=4, num_key_value_heads=2, head_dim=32, vocab_size=TINY_VOCAB,
                     rms_norm_eps=1e-5, rope_theta=10000.0, max_position_embeddings=1024, pad_token_id=0,
                     tie_word_embeddings=False),
    vision_config=dict(hidden_size=128, intermediate_size=512, num_hidden_layers=2, num_attention_heads=4,
                       image_size=128, patch_size=16),
    scale_factor=2, image_token_id=3, tie_word_embeddings=False)
# Named tiny geometries (`--vlm NAME`; checkpoints carry their own, so loading needs no name). Measured with CSD on
# the 1,200-episode recording (docs/EXPERIMENTS.md, "More image tokens move CSD further"): 64 tokens beat 16 (54-57 % vs 48 %).
WIDE_TEXT = {**TINY_VLM["text_config"], "hidden_size": 256, "intermediate_size": 768, "num_attention_heads": 8,
             "num_key_value_heads": 4}
WIDER_TEXT = {**WIDE_TEXT, "hidden_size": 384, "intermediate_size": 1152, "num_attention_heads": 12}
TINY_GEOMETRIES = {
    "tiny": TINY_VLM,
    "tiny64": {**TINY_VLM, "scale_factor": 1},  # 64 tokens: the same 8x8 patches, no pixel shuffle
    "tiny64p8": {**TINY_VLM, "vision_config": {**TINY_VLM["vision_config"], "patch_size": 8}},  # 16x16 patches, shuffle 2
    "tiny64w": {**TINY_VLM, "scale_factor": 1, "text_config": WIDE_TEXT},  # tiny64 with the text model twice as wide
    "tiny64p8w": {**TINY_VLM, "vision_config": {**TINY_VLM["vision_config"], "patch_size": 8},
                  "text_config": WIDE_TEXT},  # tiny64p8's 8 px patches with tiny64w's wide text model
    "tiny64ww": {**TINY_VLM, "scale_factor": 1, "text_config": WIDE_TEXT,  # tiny64w with the vision tower as wide
                 "vision_config": {**TINY_VLM["vision_config"], "hidden_size": 256, "intermediate_size": 1024}},
    "tiny64w3": {**TINY_VLM, "scale_factor": 1, "text_config": WIDER_TEXT},  # tiny64 with the text model 3x as wide
}
SPECIAL_TOKENS = ["<pad>", "<|im_start|>", "<end_of_utterance>", "<image>", "<fake_token_around_image>",
                  "<global-img>"]  # ids 0..5 in every tiny tokenizer; <image> = 3 = TINY_VLM image_token_id
CHAT_TEMPLATE = (  # SmolVLM's turn format: "<|im_start|>User:<image>text<end_of_utterance>\nAssistant: label"
    "{% for m in messages %}{% if loop.first %}<|im_start|>{% endif %}{{ m['role'] | capitalize }}:"
    "{% if m['content'] is string %} {{ m['content'] }}{% else %}"
    "{% if m['content'][0]['type'] == 'text' %} {% endif %}{% for c in m['content'] %}"
    "{% if c['type'] == 'image' %}<image>{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}Assistant:{% endif %}")
SMOLVLM2_BASE_VOCAB = 49152  # SmolLM2's vocabulary; SmolVLM2's added tokens follow it (vocab_size 49,280)
SMOLVLM2_SPECIAL_IDS = {  # the hub tokenizer's special tokens at their ids (SmolVLM2-256M-Video-Instruct's
    "<|endoftext|>": 0, "<|im_start|>": 1, "<|im_end|>": 2,  # added_tokens.json; pad = <|im_end|>, config pad 2)
    "<global-img>": 49152, **{f"<row_{r}_col_{c}>": 49152 + 6 * (r - 1) + c for r in range(1, 7) for c in range(1, 7)},
    "<fake_token_around_image>": 49189, "<image>": 49190,
    **{f"<|reserved_special_token_{i}|>": 49191 + i for i in range(88)},  # ids 49191-49278 reserved (names: ours)
    "<end_of_utterance>": 49279}
STANDIN_FILLER = "<stand_in_{}>"  # the stand-in's unused ids up to SMOLVLM2_BASE_VOCAB; also how one is recognised
STANDIN_BPE_VOCAB = 4096  # merges learnt here: about one token per word of the prompts, as SmolLM2's BPE has


def tiny_corpus(extra_corpus=()) -> list[str]:
    """Fixed training text of the tiny tokenizer: tabletop instructions, the 3x3 labels, chat words, extras."""
    colours = ["red", "green", "blue", "yellow", "orange", "purple", "white", "black"]
    shapes = ["cube", "block", "cylinder", "ball", "box", "object"]
    places = ["plate", "bowl", "basket", "tray", "table", "landmark"]
    rel = ["left of", "right of", "in front of", "behind", "next to", "near"]
    lines = [f"{v} the {c} {s}" for v in ("pick up", "put", "push", "stack", "place", "move", "grasp", "lift")
             for c in colours for s in shapes]
    lines += [f"put the {c} {s} {p} the {q}" for c in colours for s in shapes[:3] for p in ("on", "in") for q in places]
    lines += [f"pick up the {s} {r} the {q} and place it on the {p}" for s in shapes for r in rel for q in places
              for p in places[:2]]
    lines += [f"{a} {b}" for a in ("top", "middle", "bottom") for b in ("left", "center", "right")] + ["center"]
    lines += ["User: Assistant: the robot needs to, then, first, second, and, it, them, other, on top of"]
    return lines + [str(x) for x in extra_corpus]


def _bpe(corpus: list[str], vocab_size: int, special_tokens: list[str]):
    """A byte-level BPE (tokenizers) trained on corpus, deterministic; special_tokens take ids 0, 1, ..."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=1, special_tokens=special_tokens,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(corpus, trainer=trainer)
    return tok


def _smolvlm_tokenizer(tok, pad: str, bos: str, eos: str) -> PreTrainedTokenizerFast:
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token=pad, bos_token=bos, eos_token=eos,
        extra_special_tokens={"image_token": "<image>", "fake_image_token": "<fake_token_around_image>",
                              "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>"},
        chat_template=CHAT_TEMPLATE)


def build_tiny_tokenizer(extra_corpus=()) -> PreTrainedTokenizerFast:
    """Byte-level BPE trained on `tiny_corpus` (deterministic), SmolVLM's special tokens, padded to TINY_VOCAB."""
    tok = _bpe(tiny_corpus(extra_corpus), TINY_VOCAB, SPECIAL_TOKENS)
    tok.add_special_tokens([f"<unused_{i}>" for i in range(TINY_VOCAB - tok.get_vocab_size())])
    return _smolvlm_tokenizer(tok, "<pad>", "<|im_start|>", "<end_of_utterance>")


def build_standin_tokenizer(extra_corpus=()) -> PreTrainedTokenizerFast:
    """SmolVLM2's tokenizer in shape only: 49,280 ids, the special tokens of SMOLVLM2_SPECIAL_IDS at their ids, pad
    <|im_end|>, eos <end_of_utterance>, bos <|im_start|>, SmolVLM's chat template; the text between them goes
    through a byte-level BPE trained on `tiny_corpus` (+ extra_corpus), whose ids 259.. are nothing like SmolLM2's
    (the unused ones, up to 49,152, are STANDIN_FILLER entries). Deterministic."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    base = [t for t, i in sorted(SMOLVLM2_SPECIAL_IDS.items(), key=lambda kv: kv[1]) if i < SMOLVLM2_BASE_VOCAB]
    learnt = json.loads(_bpe(tiny_corpus(extra_corpus), STANDIN_BPE_VOCAB, base).to_str())["model"]
    vocab = learnt["vocab"]
    vocab.update({STANDIN_FILLER.format(i): i for i in range(len(vocab), SMOLVLM2_BASE_VOCAB)})
    merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in learnt["merges"]]
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens(list(SMOLVLM2_SPECIAL_IDS))  # in id order: each lands on its real id
    wrong = {t: tok.token_to_id(t) for t, i in SMOLVLM2_SPECIAL_IDS.items() if tok.token_to_id(t) != i}
    assert not wrong and tok.get_vocab_size() == SMOLVLM2_256M["text_config"]["vocab_size"], wrong
    return _smolvlm_tokenizer(tok, "<|im_end|>", "<|im_start|>", "<end_of_utterance>")


def is_standin(processor) -> bool:
    """Whether a processor's tokenizer is build_standin_tokenizer's (recognised by its filler entries)."""
    tok = getattr(processor, "tokenizer", processor)
    return tok.convert_tokens_to_ids(STANDIN_FILLER.format(SMOLVLM2_BASE_VOCAB - 1)) == SMOLVLM2_BASE_VOCAB - 1


def announce_standin(where: str, why: str = ""):
    print(f"stand-in tokenizer ({where}{'; ' + why if why else ''}): SmolVLM2's 49,280 ids and special tokens, a BPE "
          f"trained here; its numbers mean nothing, its shapes everything")


def build_processor(tokenizer, image_size: int, image_seq_len: int) -> SmolVLMProcessor:
    image_processor = SmolVLMImageProcessorPil(do_image_splitting=False, size={"longest_edge": image_size},
                                               max_image_size={"longest_edge": image_size})
    return SmolVLMProcessor(image_processor=image_processor, tokenizer=tokenizer,
                            video_processor=SmolVLMVideoProcessor(), image_seq_len=image_seq_len)


_LOADED_STANDINS: set[str] = set()  # folders whose stand-in load_processor has announced


def load_processor(path) -> SmolVLMProcessor:
    """SmolVLMProcessor from a folder or hub id written by `save_pretrained`, without torchvision (AutoProcessor
    needs it for the video processor): tokenizer + PIL image processor + image_seq_len, reassembled. A saved
    stand-in (build_standin_tokenizer) says so the first time its folder is loaded in a process."""
    if not Path(path).is_dir():
        from huggingface_hub import snapshot_download
        path = snapshot_download(str(path), allow_patterns=["*.json", "*.jinja", "*.txt"])
    config_file = Path(path) / "processor_config.json"
    if not config_file.exists():
        raise FileNotFoundError(f"{path}: no processor_config.json (expected a SmolVLMProcessor save_pretrained)")
    seq_len = json.loads(config_file.read_text()).get("image_seq_len", 64)
    image_processor = SmolVLMImageProcessorPil.from_pretrained(path)
    processor = SmolVLMProcessor(image_processor=image_processor, tokenizer=AutoTokenizer.from_pretrained(path),
                                 video_processor=SmolVLMVideoProcessor(), image_seq_len=seq_len)
    if is_standin(processor) and str(path) not in _LOADED_STANDINS:  # once per folder: a policy built from csd.ckpt
        _LOADED_STANDINS.add(str(path))                               # loads its processor twice
        announce_standin(f"loaded from {path}")
    return processor


def image_seq_len(config: SmolVLMConfig) -> int:
    v = config.vision_config
    return (v.image_size // v.patch_size) ** 2 // config.scale_factor ** 2


def random_vlm_processor(name_or_path: str, config: SmolVLMConfig, extra_corpus=()) -> SmolVLMProcessor:
    """The processor beside random weights (pretrained=False): a folder's own saved processor; for PAPER_VLM the hub's
    (downloaded or cached) when it can be had, else the stand-in, announced -- never silently."""
    if Path(name_or_path).is_dir():
        return load_processor(name_or_path)
    try:
        return load_processor(name_or_path)
    except Exception as e:  # offline or unreachable hub: the stand-in, with the reason on its one line
        why = f"{name_or_path} not reachable: {type(e).__name__}"
    tokenizer = build_standin_tokenizer(extra_corpus)
    announce_standin("built", why)
    return build_processor(tokenizer, config.vision_config.image_size, image_seq_len(config))


def load_vlm(name_or_path: str, image_size: int | None = None, extra_corpus=(), pretrained: bool = True):
    """-> (SmolVLMForConditionalGeneration with LM head, SmolVLMProcessor).

    "tiny" (or another TINY_GEOMETRIES name): random init + the locally trained tokenizer (no network). A hub id /
    folder: from_pretrained; with pretrained=False random weights, from the embedded SmolVLM2-256M geometry
    (PAPER_VLM) or a folder's config.json, and random_vlm_processor's processor."""
    tiny = name_or_path in TINY_GEOMETRIES
    folder = Path(name_or_path).is_dir()
    if tiny or not pretrained:
        if not (tiny or folder or name_or_path == PAPER_VLM):
            raise ValueError(f"pretrained=False builds only {', '.join(TINY_GEOMETRIES)}, {PAPER_VLM!r} or a local "
                             f"folder with config.json, not {name_or_path!r}")
        if folder and not tiny:
            config = SmolVLMConfig.from_pretrained(name_or_path)
        else:
            config = SmolVLMConfig(**json.loads(json.dumps(TINY_GEOMETRIES[name_or_path] if tiny else SMOLVLM2_256M)))
        if image_size is not None:
            config.vision_config.image_size = image_size
        if tiny:
            tokenizer = build_tiny_tokenizer(extra_corpus)
            assert tokenizer.convert_tokens_to_ids("<image>") == config.image_token_id
            processor = build_processor(tokenizer, config.vision_config.image_size, image_seq_len(config))
        else:
            processor = random_vlm_processor(name_or_path, config, extra_corpus)
        tok = processor.tokenizer
        if len(tok) > config.text_config.vocab_size or tok.convert_tokens_to_ids("<image>") != config.image_token_id:
            raise ValueError(f"{name_or_path}: the processor's tokenizer ({len(tok)} ids, <image> = "
                             f"{tok.convert_tokens_to_ids('<image>')}) does not fit the model (vocab_size "
                             f"{config.text_config.vocab_size}, image_token_id {config.image_token_id})")
        vlm = SmolVLMForConditionalGeneration(config)
        vlm.generation_config.eos_token_id = tok.eos_token_id
        vlm.generation_config.pad_token_id = tok.pad_token_id
        return vlm, processor
    vlm = SmolVLMForConditionalGeneration.from_pretrained(name_or_path, dtype=torch.float32)  # hub weights are bf16
    if image_size is not None and image_size != vlm.config.vision_config.image_size:
        raise ValueError(f"{name_or_path} was trained at image_size {vlm.config.vision_config.image_size}, "
                         f"got image_size={image_size}")
    return vlm, load_processor(name_or_path)
