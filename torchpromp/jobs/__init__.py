"""The recipe-driven main job (``torchpromp generate``), replay, the paper's figure
reproductions and the command line."""
