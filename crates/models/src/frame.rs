//! The current frame as keypoints (beyond the paper; `action_model.frame_keypoints`):
//! a small CNN at half the frame's resolution whose last layer gives one map
//! per keypoint, a spatial softmax over each map, and the expected (x, y)
//! under it (Levine et al. 2016, robomimic's visual encoder). p_θ2 gets these
//! coordinates through an MLP, added to its language token as proprioception
//! is. The video tokens place a goal only to its 4×4-px cell of a lossy
//! VQ-VAE; an expectation over a softmax is sub-pixel.

use crate::layers::{Activation, Mlp};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// Channels of the CNN's layers.
const CHANNELS: i64 = 32;
/// Groups of its group norms.
const GROUPS: i64 = 8;

#[derive(Debug)]
pub struct FrameEncoder {
    convs: Vec<(nn::Conv2D, nn::GroupNorm)>,
    maps: nn::Conv2D,
    mlp: Mlp,
}

impl FrameEncoder {
    /// `keypoints` maps, their 2·`keypoints` coordinates embedded to `width`.
    pub fn new(vs: nn::Path, keypoints: i64, width: i64) -> Self {
        let conv = |i: usize, input: i64, stride: i64| {
            let c = nn::ConvConfig { stride, padding: 1, ..Default::default() };
            (
                nn::conv2d(&vs / "convs" / i / "conv", input, CHANNELS, 3, c),
                nn::group_norm(&vs / "convs" / i / "norm", GROUPS, CHANNELS, Default::default()),
            )
        };
        Self {
            // Stride 2 first: 64-px frames give 32×32 maps, two pixels a cell.
            convs: vec![conv(0, 3, 2), conv(1, CHANNELS, 1), conv(2, CHANNELS, 1)],
            maps: nn::conv2d(&vs / "maps", CHANNELS, keypoints, 1, Default::default()),
            mlp: Mlp::new(&vs / "mlp", 2 * keypoints, width, width, Activation::Mish),
        }
    }

    /// Frames `[B, 3, H, W]` with values in [0, 1] → `[B, W]` (a
    /// multi-view frame is its views stacked, `H` = views · S, and each
    /// keypoint's softmax spans all of them).
    pub fn forward(&self, frames: &Tensor) -> Tensor {
        let mut h = frames * 2.0 - 1.0;
        for (conv, norm) in &self.convs {
            h = norm.forward(&conv.forward(&h)).mish();
        }
        self.mlp.forward(&expected_coordinates(&self.maps.forward(&h)).flatten(1, -1))
    }
}

/// The expected (x, y) `[B, K, 2]` of each of the `K` maps `[B, K, H, W]`
/// under a softmax over its cells, in [-1, 1] from the first column (row)
/// of cell centres to the last.
pub fn expected_coordinates(maps: &Tensor) -> Tensor {
    let (b, k, h, w) = maps.size4().expect("maps [B, K, H, W]");
    let p = maps.to_kind(Kind::Float).view([b, k, h * w]).softmax(-1, Kind::Float).view([b, k, h, w]);
    let axis = |n: i64| Tensor::linspace(-1.0, 1.0, n, (Kind::Float, maps.device()));
    let x = (p.sum_dim_intlist([2].as_slice(), false, Kind::Float) * axis(w)).sum_dim_intlist([-1].as_slice(), false, Kind::Float);
    let y = (p.sum_dim_intlist([3].as_slice(), false, Kind::Float) * axis(h)).sum_dim_intlist([-1].as_slice(), false, Kind::Float);
    Tensor::stack(&[x, y], -1)
}

/// `N` frames of `(views · S) × S × 3` u8 (row-major, RGB, views stacked
/// top to bottom) → `[N, 3, views · S, S]` in [0, 1].
pub fn frames_to_tensor(frames: &[u8], size: usize, views: usize, device: Device) -> Tensor {
    let height = views * size;
    let n = frames.len() / (height * size * 3);
    assert_eq!(frames.len(), n * height * size * 3, "whole {views} × {size}×{size} RGB frames");
    let x = Tensor::from_slice(frames).view([n as i64, height as i64, size as i64, 3]).permute([0, 3, 1, 2]);
    x.to_kind(Kind::Float).to_device(device) / 255.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::OptimizerConfig;

    /// A map that is −∞ everywhere but one cell puts all its mass there, so
    /// its expected coordinates are that cell's centre on the [-1, 1] grid.
    #[test]
    fn expected_coordinates_of_a_peaked_map_are_its_cell() {
        let maps = Tensor::full([1, 2, 5, 9], -1e9, (Kind::Float, Device::Cpu));
        let _ = maps.get(0).get(0).get(1).get(6).fill_(0.0); // row 1, column 6
        let _ = maps.get(0).get(1).get(4).get(0).fill_(0.0); // row 4, column 0
        let c = Vec::<f32>::try_from(expected_coordinates(&maps).flatten(0, -1)).unwrap();
        let want = [-1.0 + 2.0 * 6.0 / 8.0, -1.0 + 2.0 / 4.0, -1.0, 1.0];
        for (got, want) in c.iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "{c:?} against {want:?}");
        }
        // A flat map's expectation is the centre.
        let flat = expected_coordinates(&Tensor::zeros([1, 1, 4, 6], (Kind::Float, Device::Cpu)));
        assert!(flat.abs().max().double_value(&[]) < 1e-6);
    }

    #[test]
    fn frames_to_tensor_keeps_channels_and_places() {
        let mut frame = vec![0u8; 4 * 4 * 3];
        frame[(1 * 4 + 2) * 3] = 255; // red at row 1, column 2
        frame[(3 * 4) * 3 + 2] = 51; // blue at row 3, column 0
        let t = frames_to_tensor(&frame, 4, 1, Device::Cpu);
        assert_eq!(t.size(), [1, 3, 4, 4]);
        assert_eq!(t.double_value(&[0, 0, 1, 2]), 1.0);
        assert!((t.double_value(&[0, 2, 3, 0]) - 0.2).abs() < 1e-6);
        assert!((t.sum(Kind::Float).double_value(&[]) - 1.2).abs() < 1e-5);
    }

    /// Where a single bright pixel sits in a dark 16×16 frame is learnt by
    /// the encoder and a linear read-out: the squared error of its regressed
    /// position falls tenfold from the start (which predicts about the mean).
    #[test]
    fn the_encoder_learns_where_a_pixel_is() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let encoder = FrameEncoder::new(&vs.root() / "enc", 8, 32);
        let head = nn::linear(&vs.root() / "head", 32, 2, Default::default());
        let mut opt = nn::Adam::default().build(&vs, 3e-3).unwrap();
        // Fresh positions from torch's generator at every call.
        let batch = || {
            let g = Tensor::randint(16 * 16, [32], (Kind::Int64, Device::Cpu));
            let mut frames = Tensor::zeros([32, 3, 16 * 16], (Kind::Float, Device::Cpu));
            let _ =
                frames.scatter_(2, &g.view([32, 1, 1]).expand([32, 3, 1], false), &Tensor::ones([32, 3, 1], (Kind::Float, Device::Cpu)));
            let xy = Tensor::stack(&[g.remainder(16), g.divide_scalar_mode(16, "floor")], 1).to_kind(Kind::Float) / 7.5 - 1.0;
            (frames.view([32, 3, 16, 16]), xy)
        };
        let loss_of = || {
            let (f, xy) = batch();
            (head.forward(&encoder.forward(&f)) - xy).square().mean(Kind::Float)
        };
        let held_out = || (0..4).map(|_| tch::no_grad(|| loss_of().double_value(&[]))).sum::<f64>() / 4.0;
        let first = held_out();
        for _ in 0..300 {
            opt.backward_step(&loss_of());
        }
        let last = held_out();
        assert!(last < first / 10.0, "squared position error {first:.4} → {last:.4}");
    }
}
