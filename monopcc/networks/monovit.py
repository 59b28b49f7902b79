"""The MonoViT DepthNet of MonoPCC: an MPViT-small encoder and an HR-Depth-style nested decoder.

State dict names follow the released MonoPCC checkpoints (`encoder.pth` → `.encoder`, `depth.pth` →
`.decoder`), each tensor once: the official files repeat the shared position encodings and every
decoder module under a second name, and hold four decoder convolutions that never run;
`monopcc.networks.official` maps those on load and save.

Inside the transformer the tokens of a path stay in one (B, H·W, C) buffer that is also the
channels-last memory of the (B, C, H, W) image, so the position-encoding convolutions and the linear
layers share it without copies. The factorised attention of all heads is one matrix product with a
block-diagonal C×C context, instead of per-head products on permuted copies.
"""
import torch
import torch.nn.functional as F
from torch import nn

from monopcc.networks.lite import ConvBlock as ReflectConv

EMBED_DIMS = (64, 128, 216, 288)
NUM_PATHS = (2, 3, 3, 3)
NUM_LAYERS = (1, 3, 6, 3)
NUM_HEADS = 8
MLP_RATIO = 4
CRPE_WINDOWS = ((3, 2), (5, 3), (7, 3))  # (kernel size, heads) of the relative position encoding
ENCODER_CHANNELS = (64, 128, 216, 288, 288)
FUSED_CHANNELS = (64, 64, 128, 256, 512)  # encoder features after the decoder's attention fusion
DECODER_CHANNELS = (16, 32, 64, 128, 256)
NUM_SCALES = 4
STRIDE = 32  # total downsampling of the deepest feature


def drop_path(x: torch.Tensor, rate: float, training: bool) -> torch.Tensor:
    """Stochastic depth: drop a residual branch x (B, ...) per sample with probability `rate`."""
    if not training or rate == 0.0:
        return x
    keep = 1.0 - rate
    mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
    return x * mask.div_(keep)


def tokens_to_image(tokens: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, H·W, C) tokens → (B, C, H, W) image in channels-last memory: a view, no copy."""
    return tokens.view(tokens.shape[0], height, width, -1).permute(0, 3, 1, 2)


def image_to_tokens(image: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) → (B, H·W, C); a view when the image is channels-last."""
    return image.permute(0, 2, 3, 1).reshape(image.shape[0], -1, image.shape[1])


class ConvBN(nn.Module):
    """Bias-free convolution, BatchNorm, optional Hardswish (the MPViT conv unit)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 1, stride: int = 1,
                 activate: bool = True):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride, kernel_size // 2, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self.activate = activate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.bn(self.conv(x))
        return F.hardswish(x) if self.activate else x


class SeparableConvBN(nn.Module):
    """3×3 depthwise then 1×1 pointwise convolution, BatchNorm, Hardswish: one patch embedding."""

    def __init__(self, channels: int, stride: int):
        super().__init__()
        self.dwconv = nn.Conv2d(channels, channels, 3, stride, 1, groups=channels, bias=False)
        self.pwconv = nn.Conv2d(channels, channels, 1, bias=False)
        self.bn = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.hardswish(self.bn(self.pwconv(self.dwconv(x))))


class PatchEmbed(nn.Module):
    def __init__(self, channels: int, stride: int):
        super().__init__()
        self.patch_conv = SeparableConvBN(channels, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.patch_conv(x)


class PatchEmbedStage(nn.Module):
    """A chain of patch embeddings, the first one halving the resolution; each link feeds one path.

    forward(x (B,C,H,W)) -> list of num_paths maps (B,C,H/2,W/2), increasingly large receptive fields.
    """

    def __init__(self, channels: int, num_paths: int):
        super().__init__()
        self.patch_embeds = nn.ModuleList(PatchEmbed(channels, 2 if i == 0 else 1) for i in range(num_paths))

    def forward(self, x: torch.Tensor) -> list:
        inputs = []
        for embed in self.patch_embeds:
            x = embed(x)
            inputs.append(x)
        return inputs


def depthwise(tokens: torch.Tensor, kernel: tuple, height: int, width: int) -> torch.Tensor:
    """Depthwise convolution of (B, H·W, C) tokens as an image with kernel = (weight (C,1,k,k), bias (C,))."""
    weight, bias = kernel
    image = tokens_to_image(tokens, height, width)
    return image_to_tokens(F.conv2d(image, weight, bias, padding=weight.shape[-1] // 2, groups=weight.shape[0]))


class ConvPosEnc(nn.Module):
    """Convolutional position encoding: tokens + depthwise 3×3 convolution of their image."""

    def __init__(self, channels: int):
        super().__init__()
        self.proj = nn.Conv2d(channels, channels, 3, 1, 1, groups=channels)
        identity = torch.zeros_like(self.proj.weight)
        identity[:, :, 1, 1] = 1.0
        self.register_buffer("identity", identity, persistent=False)

    def kernel(self) -> tuple:
        """x + proj(x) as one depthwise convolution: the identity added at the kernel centre."""
        return self.proj.weight + self.identity, self.proj.bias


class ConvRelPosEnc(nn.Module):
    """Convolutional relative position encoding: q ⊙ depthwise-conv(v), the window size per head group.

    The three windows (3, 5, 7 over 2, 3, 3 heads) run as one 7×7 depthwise convolution whose
    smaller kernels are zero-padded at its centre: the same sums without splitting the channels.
    """

    def __init__(self, channels: int):
        super().__init__()
        head_channels = channels // NUM_HEADS
        self.conv_list = nn.ModuleList(
            nn.Conv2d(heads * head_channels, heads * head_channels, k, 1, k // 2, groups=heads * head_channels)
            for k, heads in CRPE_WINDOWS)

    def kernel(self) -> tuple:
        """(C,1,7,7) weight and (C,) bias of the three window convolutions as one."""
        size = max(k for k, _ in CRPE_WINDOWS)
        weight = self.conv_list[0].weight.new_zeros(sum(conv.out_channels for conv in self.conv_list), 1, size, size)
        start = 0
        for conv in self.conv_list:  # slice assignment keeps every shape static, so ONNX export sees the kernel size
            k, channels = conv.kernel_size[0], conv.out_channels
            offset = (size - k) // 2
            weight[start:start + channels, :, offset:offset + k, offset:offset + k] = conv.weight
            start += channels
        return weight, torch.cat([conv.bias for conv in self.conv_list])


class FactorAttention(nn.Module):
    """Factorised attention, scale·q·(softmax_N(k)ᵀ v) per head, plus the relative position encoding.

    All heads at once: the context softmax(k)ᵀ v is computed as one C×C product and masked to its
    per-head diagonal blocks, so q times it gives each head's product against its own context.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)
        head = torch.arange(channels) // (channels // NUM_HEADS)
        scale = (channels // NUM_HEADS) ** -0.5
        self.register_buffer("scaled_head_mask", scale * (head[:, None] == head[None, :]).float(), persistent=False)

    def forward(self, x: torch.Tensor, crpe_kernel: tuple, height: int, width: int) -> torch.Tensor:
        """x (B, H·W, C) normalised tokens -> (B, H·W, C); crpe_kernel from `ConvRelPosEnc.kernel`."""
        batch, tokens, channels = x.shape
        q, k, v = self.qkv(x).view(batch, tokens, 3, channels).permute(2, 0, 1, 3).contiguous()
        context = torch.bmm(k.softmax(dim=1).transpose(1, 2), v) * self.scaled_head_mask  # (B, C, C)
        crpe = q * depthwise(v, crpe_kernel, height, width)
        return self.proj(torch.baddbmm(crpe, q, context))


class Mlp(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.fc1 = nn.Linear(channels, MLP_RATIO * channels)
        self.fc2 = nn.Linear(MLP_RATIO * channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class MHCALayer(nn.Module):
    """One transformer layer: position encoding, factorised attention, MLP, pre-norm residuals."""

    def __init__(self, channels: int, drop_path_rate: float):
        super().__init__()
        self.factoratt_crpe = FactorAttention(channels)
        self.mlp = Mlp(channels)
        self.norm1 = nn.LayerNorm(channels, eps=1e-6)
        self.norm2 = nn.LayerNorm(channels, eps=1e-6)
        self.drop_path_rate = drop_path_rate

    def forward(self, x, cpe_kernel: tuple, crpe_kernel: tuple, height: int, width: int):
        x = depthwise(x, cpe_kernel, height, width)
        attention = self.factoratt_crpe(self.norm1(x), crpe_kernel, height, width)
        x = x + drop_path(attention, self.drop_path_rate, self.training)
        return x + drop_path(self.mlp(self.norm2(x)), self.drop_path_rate, self.training)


class MHCAPath(nn.Module):
    """One path of a stage: layers that share one position encoding and one relative encoding.

    forward(image (B,C,H,W)) -> (B,C,H,W), channels-last.
    """

    def __init__(self, channels: int, drop_path_rates: list):
        super().__init__()
        self.cpe = ConvPosEnc(channels)
        self.crpe = ConvRelPosEnc(channels)
        self.MHCA_layers = nn.ModuleList(MHCALayer(channels, rate) for rate in drop_path_rates)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        height, width = image.shape[-2:]
        cpe_kernel, crpe_kernel = self.cpe.kernel(), self.crpe.kernel()  # shared by the layers
        x = image_to_tokens(image.contiguous(memory_format=torch.channels_last))
        for layer in self.MHCA_layers:
            x = layer(x, cpe_kernel, crpe_kernel, height, width)
        return tokens_to_image(x, height, width)


class InvertedResidual(nn.Module):
    """The local (convolutional) path of a stage: 1×1, depthwise 3×3, 1×1 with a residual."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = ConvBN(channels, channels)
        self.dwconv = nn.Conv2d(channels, channels, 3, 1, 1, groups=channels, bias=False)
        self.norm = nn.BatchNorm2d(channels)
        self.conv2 = ConvBN(channels, channels, activate=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.hardswish(self.norm(self.dwconv(self.conv1(x)))))


class MHCAStage(nn.Module):
    """Transformer paths over the patch-embedded inputs and a local path, concatenated and mixed 1×1.

    forward(inputs: num_paths maps (B,C,H,W)) -> (B,out_channels,H,W).
    """

    def __init__(self, channels: int, out_channels: int, num_paths: int, drop_path_rates: list):
        super().__init__()
        self.mhca_blks = nn.ModuleList(MHCAPath(channels, drop_path_rates) for _ in range(num_paths))
        self.InvRes = InvertedResidual(channels)
        self.aggregate = ConvBN(channels * (num_paths + 1), out_channels)

    def forward(self, inputs: list) -> torch.Tensor:
        outputs = [self.InvRes(inputs[0])] + [path(x) for path, x in zip(self.mhca_blks, inputs)]
        return self.aggregate(torch.cat(outputs, dim=1))


def drop_path_schedule(rate: float) -> list:
    """Per-stage lists of per-layer drop-path rates, rising linearly from 0 to `rate` over all layers."""
    rates = torch.linspace(0, rate, sum(NUM_LAYERS)).tolist()
    starts = [sum(NUM_LAYERS[:i]) for i in range(len(NUM_LAYERS))]
    return [rates[start:start + n] for start, n in zip(starts, NUM_LAYERS)]


class MPViTEncoder(nn.Module):
    """MPViT-small on a raw [0, 1] image (no normalisation, as the official DepthNet).

    forward(image (B,3,H,W)) -> 5 features: (B,64,H/2,W/2), (B,128,H/4,W/4), (B,216,H/8,W/8),
    (B,288,H/16,W/16), (B,288,H/32,W/32), channels-last memory.
    """

    def __init__(self, drop_path_rate: float = 0.2):
        super().__init__()
        self.stem = nn.Sequential(ConvBN(3, EMBED_DIMS[0] // 2, 3, 2), ConvBN(EMBED_DIMS[0] // 2, EMBED_DIMS[0], 3))
        self.patch_embed_stages = nn.ModuleList(
            PatchEmbedStage(dim, paths) for dim, paths in zip(EMBED_DIMS, NUM_PATHS))
        out_dims = EMBED_DIMS[1:] + EMBED_DIMS[-1:]
        self.mhca_stages = nn.ModuleList(
            MHCAStage(dim, out, paths, rates)
            for dim, out, paths, rates in zip(EMBED_DIMS, out_dims, NUM_PATHS, drop_path_schedule(drop_path_rate)))

    def forward(self, image: torch.Tensor) -> list:
        features = [self.stem(image.contiguous(memory_format=torch.channels_last))]
        for embed, stage in zip(self.patch_embed_stages, self.mhca_stages):
            features.append(stage(embed(features[-1])))
        return features


def upsample(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2, mode="nearest")


def squeeze_excite(x: torch.Tensor, fc: nn.Sequential) -> torch.Tensor:
    """Channel attention: x (B,C,H,W) scaled by sigmoid(fc(mean over H, W))."""
    return x * torch.sigmoid(fc(x.mean(dim=(2, 3))))[:, :, None, None]


def channel_mlp(channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(channels, channels // 16, bias=False), nn.ReLU(),
                         nn.Linear(channels // 16, channels, bias=False))


class AttentionFusion(nn.Module):
    """An encoder feature through channel attention, then 3×3 convolution (zero padding) and ReLU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.ca = nn.Module()
        self.ca.fc = channel_mlp(in_channels)
        self.conv_se = nn.Conv2d(in_channels, out_channels, 3, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv_se(squeeze_excite(x, self.ca.fc)))


class AttentionNode(nn.Module):
    """A last-column decoder node: [upsampled deeper node, skips] → channel attention → 1×1 conv, ReLU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.fc = channel_mlp(in_channels)
        self.conv_se = nn.Conv2d(in_channels, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv_se(squeeze_excite(x, self.fc)))


class ConvELU(nn.Module):
    """3×3 convolution with reflection padding, then ELU (the HR-Depth conv unit)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = ReflectConv(in_channels, out_channels, activate=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.elu(self.conv(x))


class Conv1x1(nn.Module):
    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


def node_channels(row: int, col: int) -> int:
    """Channels of decoder node X_row,col (col 0: the fused encoder feature)."""
    return FUSED_CHANNELS[row] // 2 if row == 0 and col > 0 else FUSED_CHANNELS[row]


def decoder_nodes() -> list:
    """(row, col) of the computed nodes in dependency order; node (r, c) needs (r+1, c−1) and (r, <c)."""
    depth = len(FUSED_CHANNELS) - 1
    return [(row, col) for col in range(1, depth + 1) for row in range(depth + 1 - col)]


def is_attention_node(row: int, col: int) -> bool:
    return row + col == len(FUSED_CHANNELS) - 1


class HRDepthDecoder(nn.Module):
    """HR-Depth nested decoder: node X_r,c joins the upsampled X_r+1,c−1 with X_r,0..c−1.

    Nodes on the last diagonal use channel attention; the others a 3×3 conv (after a 1×1 squeeze
    when there are several skips). forward(5 encoder features) -> 4 sigmoid disparities,
    index s = (B,1,H/2^s,W/2^s), from X_0,4 upsampled (s=0), X_0,4, X_1,3 and X_2,2.
    """

    def __init__(self):
        super().__init__()
        convs = {}
        for i in range(4, 0, -1):
            convs[f"f{i}"] = AttentionFusion(ENCODER_CHANNELS[i], FUSED_CHANNELS[i])
        for row, col in decoder_nodes():  # the reduction of the deeper node before it is upsampled
            channels = node_channels(row + 1, col - 1)
            convs[f"X_{row + 1}{col - 1}_Conv_0"] = ConvELU(channels, channels // 2)
        convs["X_04_Conv_0"] = ConvELU(node_channels(0, 4), node_channels(0, 4) // 2)
        convs["X_04_Conv_1"] = ConvELU(node_channels(0, 4) // 2, DECODER_CHANNELS[0])
        attention_first = sorted(decoder_nodes(), key=lambda node: not is_attention_node(*node))
        for row, col in attention_first:  # the official module order, which its checkpoints' alias indices follow
            in_channels = node_channels(row + 1, col - 1) // 2 + sum(node_channels(row, c) for c in range(col))
            out_channels = node_channels(row, col)
            if is_attention_node(row, col):
                convs[f"X_{row}{col}_attention"] = AttentionNode(in_channels, out_channels)
            elif col == 1:
                convs[f"X_{row + 1}{col - 1}_Conv_1"] = ConvELU(in_channels, out_channels)
            else:
                convs[f"X_{row}{col}_downsample"] = Conv1x1(in_channels, 2 * out_channels)
                convs[f"X_{row + 1}{col - 1}_Conv_1"] = ConvELU(2 * out_channels, out_channels)
        for s in range(NUM_SCALES):
            convs[f"dispconv{s}"] = ReflectConv(DECODER_CHANNELS[s], 1, activate=False)
        self.convs = nn.ModuleDict(convs)

    def node(self, row: int, col: int, nodes: dict) -> torch.Tensor:
        """X_row,col from the nodes computed so far."""
        deeper = self.convs[f"X_{row + 1}{col - 1}_Conv_0"](nodes[row + 1, col - 1])
        x = torch.cat([upsample(deeper)] + [nodes[row, c] for c in range(col)], dim=1)
        if is_attention_node(row, col):
            return self.convs[f"X_{row}{col}_attention"](x)
        if col > 1:
            x = self.convs[f"X_{row}{col}_downsample"](x)
        return self.convs[f"X_{row + 1}{col - 1}_Conv_1"](x)

    def forward(self, features: list) -> list:
        nodes = {(0, 0): features[0]}
        for i in range(1, len(features)):
            nodes[i, 0] = self.convs[f"f{i}"](features[i])
        for row, col in decoder_nodes():
            nodes[row, col] = self.node(row, col, nodes)
        full = self.convs["X_04_Conv_1"](upsample(self.convs["X_04_Conv_0"](nodes[0, 4])))
        inputs = [full, nodes[0, 4], nodes[1, 3], nodes[2, 2]]
        return [torch.sigmoid(self.convs[f"dispconv{s}"](x)) for s, x in enumerate(inputs)]


class MonoViTDepthNet(nn.Module):
    """MonoViT: MPViT-small encoder + HR-Depth decoder, the DepthNet of the released MonoPCC models.

    forward(image (B,3,H,W) raw [0,1], H and W multiples of 32) -> 4 disparities (B,1,H/2^s,W/2^s),
    s = 0..3, sigmoid (map with `disp_to_depth`).
    """

    def __init__(self, drop_path_rate: float = 0.2):
        super().__init__()
        self.encoder = MPViTEncoder(drop_path_rate)
        self.decoder = HRDepthDecoder()

    def decode(self, features: list, image: torch.Tensor) -> list:
        """The disparities from `encoder(image)`'s features: training's batched path to `forward`."""
        return self.decoder(features)

    def forward(self, image: torch.Tensor) -> list:
        height, width = image.shape[-2:]
        if height % STRIDE or width % STRIDE:
            raise ValueError(f"MonoViT needs height and width divisible by {STRIDE}, got {height}x{width}")
        return self.decode(self.encoder(image), image)
