from .denoisers import DENOISERS, DQLMLPDenoiser, ResidualMLPDenoiser, SinusoidalTimeEmbedding, make_denoiser

__all__ = ["DENOISERS", "DQLMLPDenoiser", "ResidualMLPDenoiser", "SinusoidalTimeEmbedding", "make_denoiser"]
