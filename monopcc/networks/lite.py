"""The "lite" DepthNet: ResNet18 encoder and a Monodepth2-style decoder with sigmoid disparities."""
import torch
import torch.nn.functional as F
from torch import nn

from monopcc.networks.resnet import WIDTH, ResnetEncoder, encoder_channels

NUM_CH_DEC = (16, 32, 64, 128, 256)
NUM_SCALES = 4


class ConvBlock(nn.Module):
    """3×3 convolution with reflection padding, then ELU."""

    def __init__(self, in_channels: int, out_channels: int, activate: bool = True):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3)
        self.activate = activate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv(F.pad(x, (1, 1, 1, 1), mode="reflect"))
        return F.elu(out) if self.activate else out


class DepthDecoder(nn.Module):
    """U-Net decoder: at each level a conv, ×2 nearest upsampling, the skip feature, another conv.

    forward(features: 5 maps from `ResnetEncoder`, logit_offset (B,1,H,W) or None) -> 4 disparities, index
    s = (B,1,H/2^s,W/2^s), sigmoid so that `disp_to_depth` can map them to a bounded depth range; the offset,
    resized to each scale, is added to the logits before the sigmoid.
    """

    def __init__(self, num_ch_enc=encoder_channels(), num_ch_dec=NUM_CH_DEC):
        super().__init__()
        levels = range(len(num_ch_dec))
        self.upconv_in = nn.ModuleList(
            ConvBlock(num_ch_enc[-1] if i == len(num_ch_dec) - 1 else num_ch_dec[i + 1], num_ch_dec[i])
            for i in levels)
        self.upconv_out = nn.ModuleList(
            ConvBlock(num_ch_dec[i] + (num_ch_enc[i - 1] if i > 0 else 0), num_ch_dec[i]) for i in levels)
        self.dispconv = nn.ModuleList(ConvBlock(num_ch_dec[s], 1, activate=False) for s in range(NUM_SCALES))

    def forward(self, features: list, logit_offset: torch.Tensor | None = None) -> list:
        x = features[-1]
        disparities = [None] * NUM_SCALES
        for i in reversed(range(len(self.upconv_in))):
            x = F.interpolate(self.upconv_in[i](x), scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], dim=1)
            x = self.upconv_out[i](x)
            if i < NUM_SCALES:
                logits = self.dispconv[i](x)
                if logit_offset is not None:
                    logits = logits + F.interpolate(logit_offset, logits.shape[-2:], mode="bilinear",
                                                    align_corners=False)
                disparities[i] = torch.sigmoid(logits)
        return disparities


class LiteDepthNet(nn.Module):
    """DepthNet: image (B,3,H,W) in [0,1], H and W multiples of 32 -> 4 sigmoid disparities.

    `.encoder(image)` gives the 5 features, which the follow-up phase also uses for L_pcp. `width`
    scales the encoder and the decoder together (64: ResNet18 and Monodepth2's decoder).
    """

    def __init__(self, width: int = WIDTH):
        super().__init__()
        self.encoder = ResnetEncoder(num_input_images=1, width=width)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc, tuple(max(4, c * width // WIDTH) for c in NUM_CH_DEC))

    def decode(self, features: list, image: torch.Tensor) -> list:
        """The disparities from `encoder(image)`'s features: training's batched path to `forward`."""
        return self.decoder(features)

    def forward(self, image: torch.Tensor) -> list:
        return self.decode(self.encoder(image), image)
