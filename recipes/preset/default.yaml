# @package _global_
# The default: small images and short episodes so the four environments finish in about 15 minutes on 2 CPU cores.
