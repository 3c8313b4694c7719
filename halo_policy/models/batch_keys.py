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
MEMORY_INPUT = "memory_input"  # (B, F, C, M) per-camera vectors in place of image features (baselines/memory_inputs.py)
MEMORY_INPUT_NOW = "memory_input_now"  # closed loop: (B, C, M) the same for the current observation
FRAME_KEY = "frame_key"  # (B, F) bool: the frame is a keyframe (hand_designed memory, envs/keyframes.py)
KEYFRAME = "keyframe"  # closed loop: (B,) bool, the current observation is a keyframe
QUERY_ORACLE = "query_oracle"  # (B, Q, O) the privileged hidden variable at each query (oracle policy)
ORACLE = "oracle"  # closed loop: (B, O) the same at the current step
ACTIONS_SINCE = "actions_since"  # closed loop: (B, stride, A) executed since the previous query
# VQA co-training (optional; present when the batch carries questions): V questions per episode
VQA_FEATURES = "vqa_features"  # (B, V, C, n, f) the observation at each question's frame
VQA_PROPRIO = "vqa_proprio"  # (B, V, P)
VQA_STEPS = "vqa_steps"  # (B, V) control step of each question's frame
VQA_STRIDES = "vqa_strides"  # (B, V) = VQA_STEPS // stride
VQA_QUESTION = "vqa_question"  # (B, V, L) Qwen3 ids of the question (in place of the instruction)
VQA_QUESTION_MASK = "vqa_question_mask"  # (B, V, L) bool
VQA_ANSWER = "vqa_answer"  # (B, V, La) compact answer-vocabulary indices ending in EOS
VQA_ANSWER_MASK = "vqa_answer_mask"  # (B, V, La) bool, False on padding (and for absent questions)
VQA_FRAME_REFS = "vqa_frame_refs"  # (B, V, R) control steps of the frames each question names, -1: none
FRAME_REFERENCE_SLOTS = 2  # R: the questions we generate name at most two frames
