"""The ground: its plane, contacts and flight frames, planting, and the figures measured on a mesh."""
