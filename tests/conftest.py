import os

# Small, repeatable hypothesis runs; CI sets no profile of its own.
from hypothesis import settings

settings.register_profile("racelog", max_examples=200, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "racelog"))
