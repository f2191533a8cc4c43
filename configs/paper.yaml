# paper profile: the paper's values, which are common/config.py's defaults (each field names its table).
# It sets nothing: it is a file like every other profile so that every profile is read the same way.
# Where CUDA is present `make up` picks it (PROFILE=paper picks it anywhere); DRY_RUN=1 shows what each run
# sets beyond these values, and from where.
{}
