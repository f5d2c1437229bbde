"""Object encoders: PushT observations -> 4 object slots of 128, in a fixed slot order.

    from wag_plan.encoders import load_encoder, load_slot_cache
    enc = load_encoder("encoder.pt")                       # slot or state encoder
    slots = enc.encode(pixels=frames_uint8, state=states)  # (B, 4, 128) float32
    cache = load_slot_cache(data_dir, enc.encoder_hash())  # {"train": (N,4,128) f16 mmap, "val": ...}
"""

from wag_plan.encoders.loading import load_encoder
from wag_plan.encoders.protocol import SLOT_NAMES, ObjectEncoder
from wag_plan.encoders.slot_attention import SlotAutoencoder, SlotEncoderConfig
from wag_plan.encoders.slot_cache import StaleSlotCacheError, encode_dataset, load_slot_cache
from wag_plan.encoders.state_encoder import StateEncoder, StateEncoderConfig

__all__ = ["SLOT_NAMES", "ObjectEncoder", "SlotAutoencoder", "SlotEncoderConfig", "StaleSlotCacheError",
           "StateEncoder", "StateEncoderConfig", "encode_dataset", "load_encoder", "load_slot_cache"]
