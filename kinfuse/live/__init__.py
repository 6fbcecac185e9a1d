"""Live rigs: sensors publish body frames, a fuser subscribes, viewers watch (issue 14)."""
