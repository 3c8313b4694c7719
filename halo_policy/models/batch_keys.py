"""Batch keys, defined once. Shapes: B episodes, F memory strides (frames), Q query strides,
C cameras, n backbone tokens, f feature size, P proprio, A action, H horizon, L text tokens."""

FEATURES = "features"  # (B, F, C, n, f) frozen-backbone tokens per frame and camera
PROPRIO = "proprio"  # (B, F, P) at each frame's step
STRIDE_ACTIONS = "stride_actions"  # (B, F, stride, A) the actions executed after each frame
FRAME_VALID = "frame_valid"  # (B, F) bool, False on padding
TEXT = "text"  # (B, L) Qwen3 token ids of the instruction
TEXT_MASK = "text_mask"  # (B, L) bool
QUERY_FEATURES = "query_features"  # (B, Q, C, n, f) the current observation of each query
QUERY_PROPRIO = "query_proprio"  # (B, Q, P)
QUERY_STEPS = "query_steps"  # (B, Q) control step of each query
QUERY_STRIDES = "query_strides"  # (B, Q) = QUERY_STEPS // stride: the query sees strides before this
TARGET_ACTIONS = "target_actions"  # (B, Q, H, A) the next H actions from each query
TARGET_MASK = "target_mask"  # (B, Q, H) bool, False past the episode's end or on padding
ACTIONS_SINCE = "actions_since"  # closed loop: (B, stride, A) executed since the previous query
