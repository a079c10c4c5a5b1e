"""Regression on a frozen pretrained encoder (issue 12): ACE's lesson applied to A-SCoRe.

The generic, expensive part of the network, the image encoder, is pretrained once (ALIKE, `lookup.encoder`) and
frozen; a scene trains only A-SCoRe's attention layers and coordinate head on the encoder's features, which are
computed once per mapping frame and augmentation draw (`features`, like ACE's feature buffer). The exported scene
is one dense-contract ONNX file holding the encoder and the trained head (`net`), which the server serves
unchanged. `train` owns the time-budgeted loop, `mapping` the one command from frames to a checked scene file.
"""
