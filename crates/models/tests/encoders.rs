//! R3M's ResNet, VC-1's ViT and the stand-in MobileNetV2 against their PyTorch references
//! (python/encoders_reference.py) on random weights saved as the released
//! checkpoints are saved and converted by python/convert_encoders.py, image
//! preparation included; the loaders' and the converter's refusals.

mod reference;

use reference::{arg, read_f32, relative_error, run, run_ok, scratch, script};
use std::path::Path;
use tch::{Device, Kind, Tensor};
use vpdd_models::mobilenet::MobileNetV2;
use vpdd_models::r3m::R3m;
use vpdd_models::released::{features_of_frames, FrameFeatures};
use vpdd_models::vc1::Vc1;

/// `n` u8 RGB frames of `h`×`w` (a fixed pattern), written for the reference.
fn frames(d: &Path, n: i64, h: i64, w: i64) -> (Tensor, std::path::PathBuf) {
    let bytes: Vec<u8> = (0..n * h * w * 3).map(|i| ((i * 7919 + i / 97) % 251) as u8).collect();
    let path = d.join(format!("frames-{n}x{h}x{w}.u8"));
    std::fs::write(&path, &bytes).unwrap();
    (Tensor::from_slice(&bytes).view([n, h, w, 3]), path)
}

/// The encoder's features of the frames against the reference's.
fn compare(model: &str, net: &dyn FrameFeatures, released: &Path, d: &Path, [n, h, w]: [i64; 3]) {
    let (x, input) = frames(d, n, h, w);
    let want = d.join(format!("{model}-{h}x{w}.f32"));
    let [n_, h_, w_] = [n, h, w].map(|v| v.to_string());
    run_ok(&[
        arg(&script("encoders_reference.py")),
        "features",
        model,
        arg(released),
        arg(&input),
        arg(&want),
        "--shape",
        n_.as_str(),
        h_.as_str(),
        w_.as_str(),
    ]);
    let want = read_f32(&want);
    // two frames a batch: the batching must not change a frame's feature
    let got: Vec<f32> = Vec::try_from(features_of_frames(net, &x, 2).to_kind(Kind::Float).flatten(0, -1)).unwrap();
    assert_eq!(got.len() as i64, n * net.dim());
    let spread = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(spread > 1e-3, "random weights that give all-zero features test nothing");
    let e = relative_error(&got, &want);
    assert!(e < 1e-3, "{model} features of {h}×{w} frames differ from the reference by {e}");
    // distinct frames give distinct features (the pooling does not wash them out)
    let rows: Vec<&[f32]> = got.chunks(net.dim() as usize).collect();
    assert!(relative_error(rows[0], rows[1]) > 1e-3, "two different frames gave one feature");
}

#[test]
fn r3m_on_random_released_weights_matches_the_pytorch_reference() {
    tch::set_num_threads(1);
    let d = scratch("r3m-reference");
    for (depth, dim) in [(50usize, 2048i64), (18, 512)] {
        let (pt, st) = (d.join(format!("r3m{depth}.pt")), d.join(format!("r3m{depth}.safetensors")));
        let depth_arg = depth.to_string();
        run_ok(&[arg(&script("encoders_reference.py")), "random", "r3m", arg(&pt), "--depth", depth_arg.as_str(), "--seed", "7"]);
        run_ok(&[arg(&script("convert_encoders.py")), "r3m", arg(&pt), arg(&st)]);
        let net = R3m::load(&st, Device::Cpu).unwrap();
        assert_eq!((net.depth, net.dim()), (depth, dim));
        // Meta-World's 64-px frames, resized to 256 and cropped to 224 as R3M's transform does
        compare("r3m", &net, &pt, &d, [3, 64, 64]);
    }
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn vc1_on_random_released_weights_matches_the_pytorch_reference() {
    tch::set_num_threads(1);
    let d = scratch("vc1-reference");
    // VC-1's layout at a small width and depth (two 64-wide heads, two blocks);
    // the loader reads both from the file, as it reads ViT-L's 1024 and 24.
    let (pt, st) = (d.join("vc1.pth"), d.join("vc1.safetensors"));
    run_ok(&[arg(&script("encoders_reference.py")), "random", "vc1", arg(&pt), "--width", "128", "--depth", "2", "--seed", "3"]);
    run_ok(&[arg(&script("convert_encoders.py")), "vc1", arg(&pt), arg(&st)]);
    let net = Vc1::load(&st, Device::Cpu).unwrap();
    assert_eq!((net.dim(), net.depth()), (128, 2));
    compare("vc1", &net, &pt, &d, [3, 64, 64]);
    // a frame wider than high: the shorter side goes to 256, the centre is cropped
    compare("vc1", &net, &pt, &d, [2, 48, 80]);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn mobilenet_on_random_released_weights_matches_the_pytorch_reference() {
    tch::set_num_threads(1);
    let d = scratch("mobilenet-reference");
    let (pt, st) = (d.join("mobilenetv2_bottleneck_wts.pt"), d.join("mobilenet.safetensors"));
    run_ok(&[arg(&script("encoders_reference.py")), "random", "mobilenet", arg(&pt), "--seed", "5"]);
    run_ok(&[arg(&script("convert_encoders.py")), "mobilenet", arg(&pt), arg(&st)]);
    let net = MobileNetV2::load(&st, Device::Cpu).unwrap();
    assert_eq!(net.dim(), 1280);
    // the whole frame resized to 224×224, square or not (no crop)
    compare("mobilenet", &net, &pt, &d, [3, 64, 64]);
    compare("mobilenet", &net, &pt, &d, [2, 48, 80]);
    // another network's file: R3M's ResNet-18 is not a MobileNetV2
    let r3m = d.join("r3m18.pt");
    run_ok(&[arg(&script("encoders_reference.py")), "random", "r3m", arg(&r3m), "--depth", "18"]);
    let out = run(&[arg(&script("convert_encoders.py")), "mobilenet", arg(&r3m), arg(&d.join("x.safetensors"))]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("not an ImageNet MobileNetV2"), "{err}");
    let e = format!("{:#}", MobileNetV2::load(&d.join("absent.safetensors"), Device::Cpu).err().unwrap());
    assert!(e.contains("no such file"), "{e}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn foreign_and_broken_encoder_weights_are_refused_with_their_path() {
    let d = scratch("encoders-foreign");
    let e = format!("{:#}", R3m::load(&d.join("absent.safetensors"), Device::Cpu).err().unwrap());
    assert!(e.contains("absent.safetensors") && e.contains("no such file"), "{e}");
    let junk = d.join("junk.safetensors");
    std::fs::write(&junk, b"not a safetensors file").unwrap();
    let e = format!("{:#}", Vc1::load(&junk, Device::Cpu).err().unwrap());
    assert!(e.contains("junk.safetensors") && e.contains("not a safetensors file"), "{e}");
    // a safetensors file of another model
    let other = d.join("other.safetensors");
    Tensor::write_safetensors(&[("encoder.weight", Tensor::zeros([2, 2], (Kind::Float, Device::Cpu)))], &other).unwrap();
    for e in [
        format!("{:#}", R3m::load(&other, Device::Cpu).err().unwrap()),
        format!("{:#}", Vc1::load(&other, Device::Cpu).err().unwrap()),
        format!("{:#}", MobileNetV2::load(&other, Device::Cpu).err().unwrap()),
    ] {
        assert!(e.contains("other.safetensors") && e.contains("convert_encoders.py"), "{e}");
    }
    // a ResNet-18 file with one tensor too many, and one with a tensor missing
    let pt = d.join("r3m18.pt");
    run_ok(&[arg(&script("encoders_reference.py")), "random", "r3m", arg(&pt), "--depth", "18"]);
    let st = d.join("r3m18.safetensors");
    run_ok(&[arg(&script("convert_encoders.py")), "r3m", arg(&pt), arg(&st)]);
    let mut tensors = Tensor::read_safetensors(&st).unwrap();
    tensors.push(("convnet.fc.weight".into(), Tensor::zeros([4, 512], (Kind::Float, Device::Cpu))));
    let extra = d.join("extra.safetensors");
    Tensor::write_safetensors(&tensors, &extra).unwrap();
    let e = format!("{:#}", R3m::load(&extra, Device::Cpu).err().unwrap());
    assert!(e.contains("does not have") && e.contains("convnet.fc.weight"), "{e}");
    tensors.retain(|(k, _)| k != "convnet.fc.weight" && k != "convnet.layer2.0.bn2.running_var");
    let short = d.join("short.safetensors");
    Tensor::write_safetensors(&tensors, &short).unwrap();
    let e = format!("{:#}", R3m::load(&short, Device::Cpu).err().unwrap());
    assert!(e.contains("no convnet.layer2.0.bn2.running_var"), "{e}");
    // the converter: a file that is not a checkpoint, and one of the other model
    let out = run(&[arg(&script("convert_encoders.py")), "vc1", arg(&junk), arg(&d.join("x.safetensors"))]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("not a readable PyTorch checkpoint"));
    let out = run(&[arg(&script("convert_encoders.py")), "vc1", arg(&pt), arg(&d.join("x.safetensors"))]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("not a VC-1 checkpoint"), "{err}");
    assert!(!d.join("x.safetensors").exists(), "nothing written for a refused file");
    std::fs::remove_dir_all(&d).unwrap();
}
