//! I3D against its PyTorch reference (python/i3d_reference.py, the layout of
//! piergiaj/pytorch-i3d) on random weights saved as the released checkpoint
//! is saved and converted by python/convert_i3d.py; the loader's refusals.

mod reference;

use reference::{arg, read_f32, relative_error, run, run_ok, scratch, script};
use tch::{Device, Kind, Tensor};
use vpdd_models::i3d::I3d;

#[test]
fn i3d_on_random_released_weights_matches_the_pytorch_reference() {
    tch::set_num_threads(1);
    let d = scratch("i3d-reference");
    let (pt, st) = (d.join("rgb_random.pt"), d.join("i3d.safetensors"));
    run_ok(&[arg(&script("i3d_reference.py")), "random", arg(&pt), "--seed", "5"]);
    run_ok(&[arg(&script("convert_i3d.py")), arg(&pt), arg(&st)]);
    let net = I3d::load(&st, Device::Cpu).unwrap();

    // The network itself on a [1, 3, 9, 224, 224] input: 9 frames is the
    // shortest clip its three temporal strides and 2-frame average take.
    tch::manual_seed(1);
    let x = Tensor::rand([1, 3, 9, 224, 224], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let raw: Vec<f32> = Vec::try_from(x.flatten(0, -1)).unwrap();
    let input = d.join("x.f32");
    std::fs::write(&input, raw.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    let want = d.join("want.f32");
    run_ok(&[arg(&script("i3d_reference.py")), "logits", arg(&pt), arg(&input), arg(&want), "--shape", "1", "9", "224", "224"]);
    let got: Vec<f32> = Vec::try_from(tch::no_grad(|| net.logits(&x)).flatten(0, -1)).unwrap();
    let want = read_f32(&want);
    assert_eq!(got.len(), 400);
    let spread = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(spread > 1e-3, "random weights that give all-zero logits test nothing");
    assert!(relative_error(&got, &want) < 1e-3, "I3D logits differ from the reference by {}", relative_error(&got, &want));

    // FVD's preparation of u8 clips: 2 clips of 4 frames of 32×32 RGB,
    // resized to 224, frames repeated to 16.
    let (b, f, size) = (2usize, 4usize, 32usize);
    let clips: Vec<u8> = (0..b * f * size * size * 3).map(|i| ((i * 7919) % 251) as u8).collect();
    let input = d.join("clips.u8");
    std::fs::write(&input, &clips).unwrap();
    let want = d.join("want-clips.f32");
    run_ok(&[arg(&script("i3d_reference.py")), "logits", arg(&pt), arg(&input), arg(&want), "--shape", "2", "4", "32", "32", "--u8"]);
    let got: Vec<f32> = Vec::try_from(net.clip_features(&clips, f, size, 1).unwrap().to_kind(Kind::Float).flatten(0, -1)).unwrap();
    assert!(relative_error(&got, &read_f32(&want)) < 1e-3, "clip features differ by {}", relative_error(&got, &read_f32(&want)));
    let e = net.clip_features(&clips[1..], f, size, 1).unwrap_err().to_string();
    assert!(e.contains("not whole clips"), "{e}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn foreign_weights_are_refused_with_their_path() {
    let d = scratch("i3d-foreign");
    // a safetensors file of another model
    let other = d.join("other.safetensors");
    Tensor::write_safetensors(&[("encoder.weight", Tensor::zeros([2, 2], (Kind::Float, Device::Cpu)))], &other).unwrap();
    let e = format!("{:#}", I3d::load(&other, Device::Cpu).err().unwrap());
    assert!(e.contains("other.safetensors") && e.contains("convert_i3d.py"), "{e}");
    let e = format!("{:#}", I3d::load(&d.join("absent.safetensors"), Device::Cpu).err().unwrap());
    assert!(e.contains("no such file"), "{e}");
    // the converter refuses a file that is not a state_dict, and one of another network
    let junk = d.join("junk.pt");
    std::fs::write(&junk, b"not a checkpoint").unwrap();
    let out = run(&[arg(&script("convert_i3d.py")), arg(&junk), arg(&d.join("x.safetensors"))]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("not a readable PyTorch checkpoint"));
    assert!(!d.join("x.safetensors").exists(), "nothing written for a refused file");
    std::fs::remove_dir_all(&d).unwrap();
}
