"""Builds lerobot 0.6.1's pi0.5 at chosen dimensions.

lerobot hard-codes its Gemma and SigLIP sizes, so `resize` rewrites the configs before
construction (it wraps `get_gemma_config` and the two model constructors of
`lerobot.policies.pi05.modeling_pi05`); nothing calls `from_pretrained`. lerobot's joint
attention reshapes to 8 heads, so both Gemma configs keep 8 heads.
"""

from lerobot.policies.pi05 import modeling_pi05


def resize(prefix, expert, vision, vocab, image_size=None, patch_size=None):
    """Makes every later `PI05Pytorch` use these sizes.

    `prefix` and `expert` are `GemmaConfig` keyword arguments (width, depth, mlp_dim,
    num_heads, num_kv_heads, head_dim); `vision` sets SigLIP attributes (hidden_size,
    intermediate_size, num_hidden_layers, num_attention_heads); `image_size` and `patch_size`
    replace SigLIP's 224 and 14 where given.
    """
    paligemma = modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma
    causal_lm = modeling_pi05.PiGemmaForCausalLM

    def gemma_config(variant):
        sizes = {"gemma_2b": prefix, "gemma_300m": expert}[variant]
        return modeling_pi05.GemmaConfig(**sizes)

    def build_paligemma(config):
        vc = config.vision_config
        for key, value in vision.items():
            setattr(vc, key, value)
        if image_size is not None:
            vc.image_size = image_size
        if patch_size is not None:
            vc.patch_size = patch_size
        vc.projection_dim = prefix["width"]
        config.text_config.vocab_size = vocab
        config._vocab_size = vocab
        return paligemma(config=config)

    def build_expert(config):
        config.vocab_size = vocab
        return causal_lm(config=config)

    modeling_pi05.get_gemma_config = gemma_config
    modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma = build_paligemma
    modeling_pi05.PiGemmaForCausalLM = build_expert
