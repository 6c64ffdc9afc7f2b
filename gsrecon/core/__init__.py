"""Foundation shared by every stage: errors, typed configs, frames, workspace, I/O.

Nothing here imports a stage.
"""
