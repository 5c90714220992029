"""Encoder, decoder and MLP heads of the latent world model (paper section 5.2)."""

from collections.abc import Sequence

import torch as th
from torch import nn

__all__ = ["ACTIVATIONS", "INPLACE_ACTIVATIONS", "ConvDecoder", "ConvEncoder", "dense", "mlp"]

ACTIVATIONS: dict[str, type[nn.Module]] = {"elu": nn.ELU, "relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh}
#: activations whose in-place version autograd can differentiate (from the result)
INPLACE_ACTIVATIONS = ("elu", "relu")


def _make_activation(activation: type[nn.Module], inplace: bool) -> nn.Module:
    return activation(inplace=True) if inplace else activation()  # type: ignore[call-arg]


def _check_image_size(height: int, width: int, depth: int) -> tuple[int, int]:
    factor = 2**depth
    if height % factor or width % factor:
        raise ValueError(
            f"frame height and width must be multiples of 2**len(encoder_channels) = {factor} "
            f"(each conv layer halves them), got {height}x{width}"
        )
    return height // factor, width // factor


class ConvEncoder(nn.Module):
    """
    CNN encoder: ``len(channels)`` convolutions with stride 2 (each halves H and W), then an optional linear layer.

    Input is a float frame already scaled to about [-0.5, 0.5] (see
    :meth:`sb3_latent_safe.common.latent.world_model.LatentWorldModel.encode`).

    :param in_channels: ``C`` of the frames
    :param height: ``H``, a multiple of ``2 ** len(channels)``
    :param width: ``W``, a multiple of ``2 ** len(channels)``
    :param channels: output channels of the conv layers (paper: 32-64-128-256)
    :param kernel_size: kernel of every conv layer (paper: 3)
    :param embed_dim: size of a final linear layer (paper: 1024); ``None`` keeps the flattened conv output
    :param activation: activation class
    :param inplace: apply the activations in place (``nn.ELU`` and ``nn.ReLU`` only; see
        :attr:`~sb3_latent_safe.common.latent.world_model.WorldModelConfig.inplace_activations`)
    """

    def __init__(
        self,
        in_channels: int,
        height: int,
        width: int,
        channels: Sequence[int],
        kernel_size: int,
        embed_dim: int | None,
        activation: type[nn.Module],
        inplace: bool = False,
    ):
        super().__init__()
        out_h, out_w = _check_image_size(height, width, len(channels))
        layers: list[nn.Module] = []
        previous = in_channels
        for out in channels:
            # padding (k-1)//2 with stride 2 halves an even size exactly for k in {3, 4, 5}
            conv = nn.Conv2d(previous, out, kernel_size, stride=2, padding=(kernel_size - 1) // 2)
            layers += [conv, _make_activation(activation, inplace)]
            previous = out
        layers.append(nn.Flatten())
        flat = previous * out_h * out_w
        if embed_dim:
            layers += [nn.Linear(flat, embed_dim), _make_activation(activation, inplace)]
        self.net = nn.Sequential(*layers)
        self.embed_dim = embed_dim or flat
        self.to(memory_format=th.channels_last)  # about 1.5x faster convolutions on CPU (oneDNN), fine on CUDA

    def forward(self, frames: th.Tensor) -> th.Tensor:
        """
        :param frames: ``(N, C, H, W)`` float
        :return: embeddings ``(N, embed_dim)``
        """
        return self.net(frames.contiguous(memory_format=th.channels_last))


class ConvDecoder(nn.Module):
    """
    Transposed-CNN decoder mirroring :class:`ConvEncoder`: a linear layer to ``channels[-1]`` maps of size
    ``(H, W) / 2 ** len(channels)``, then ``len(channels)`` transposed convolutions with stride 2 (each doubles the
    size), the last one to ``out_channels`` without activation. Outputs per-pixel logits.

    :param feature_dim: size of the latent features ``[belief, state]``
    :param out_channels: ``C`` of the frames
    :param height: ``H``
    :param width: ``W``
    :param channels: the encoder's channels (used in reverse order)
    :param kernel_size: kernel of every transposed conv
    :param activation: activation class
    :param inplace: apply the activations in place (as :class:`ConvEncoder`)
    """

    def __init__(
        self,
        feature_dim: int,
        out_channels: int,
        height: int,
        width: int,
        channels: Sequence[int],
        kernel_size: int,
        activation: type[nn.Module],
        inplace: bool = False,
    ):
        super().__init__()
        self.start_shape = (channels[-1], *_check_image_size(height, width, len(channels)))
        self.linear = nn.Sequential(
            nn.Linear(feature_dim, int(th.Size(self.start_shape).numel())), _make_activation(activation, inplace)
        )
        padding = (kernel_size - 1) // 2
        output_padding = 2 + 2 * padding - kernel_size  # makes out = 2 * in for stride 2
        layers: list[nn.Module] = []
        widths = [*reversed(channels[:-1]), out_channels]
        previous = channels[-1]
        for i, out in enumerate(widths):
            layers.append(nn.ConvTranspose2d(previous, out, kernel_size, 2, padding, output_padding))
            if i < len(widths) - 1:
                layers.append(_make_activation(activation, inplace))
            previous = out
        self.net = nn.Sequential(*layers)
        self.to(memory_format=th.channels_last)

    def forward(self, features: th.Tensor) -> th.Tensor:
        """
        :param features: ``(N, feature_dim)``
        :return: logits ``(N, C, H, W)`` (in channels-last memory layout)
        """
        x = self.linear(features).view(-1, *self.start_shape)  # (N, F) -> (N, C_last, h, w)
        return self.net(x.contiguous(memory_format=th.channels_last))


def dense(in_dim: int, out_dim: int, activation: type[nn.Module], layer_norm: bool = False) -> list[nn.Module]:
    """
    :return: ``Linear`` (then ``LayerNorm`` if ``layer_norm``, as in DreamerV2/V3) and the activation
    """
    if layer_norm:
        return [nn.Linear(in_dim, out_dim, bias=False), nn.LayerNorm(out_dim), activation()]
    return [nn.Linear(in_dim, out_dim), activation()]


def mlp(
    in_dim: int, out_dim: int, hidden_size: int, layers: int, activation: type[nn.Module], layer_norm: bool = False
) -> nn.Sequential:
    """
    ``layers`` hidden dense layers of ``hidden_size`` units, then a linear output (the paper's heads: 3 x 128).

    :param in_dim: input size
    :param out_dim: output size
    :param hidden_size: hidden units per layer
    :param layers: number of hidden layers
    :param activation: activation class
    :param layer_norm: normalise each hidden layer before its activation
    :return: the network
    """
    modules: list[nn.Module] = []
    previous = in_dim
    for _ in range(layers):
        modules += dense(previous, hidden_size, activation, layer_norm)
        previous = hidden_size
    modules.append(nn.Linear(previous, out_dim))
    return nn.Sequential(*modules)
