use super::*;

fn tiny_text() -> &'static str {
    PRESETS.iter().find(|(n, _)| *n == "tiny").unwrap().1
}

/// The tiny preset with one edit, which must apply (a preset that changed
/// shape would otherwise turn these tests into checks of the unedited preset).
fn tiny_with(from: &str, to: &str) -> String {
    assert!(tiny_text().contains(from), "the tiny preset has no `{from}`");
    tiny_text().replacen(from, to, 1)
}

fn err_of(text: &str) -> String {
    let e = Config::from_toml_str(text, "test.toml").unwrap_err().to_string();
    assert_eq!(e.lines().count(), 1, "error must be one line: {e:?}");
    e
}

#[test]
fn presets_load_and_have_the_reference_sizes() {
    let paper = Config::preset("paper").unwrap();
    assert_eq!(paper.tokens_per_clip(), 576);
    assert_eq!(paper.vocab(), Vocab::new(2048, 48));
    assert_eq!(paper.vocab().mask(), 2096);
    assert_eq!(paper.action_tokens(), 16);
    let tiny = Config::preset("tiny").unwrap();
    assert_eq!(tiny.tokens_per_clip(), 256);
    assert!(Config::preset("micro").is_ok());
}

#[test]
fn round_trips_through_toml() {
    let tiny = Config::preset("tiny").unwrap();
    let back = Config::from_toml_str(&tiny.to_toml(), "x").unwrap();
    assert_eq!(tiny, back);
    assert_eq!(Config::hash_of(&tiny), Config::hash_of(&back));
    let mut other = tiny.clone();
    other.seed = 1;
    assert_ne!(Config::hash_of(&tiny), Config::hash_of(&other));
}

#[test]
fn unknown_key_is_named() {
    let text = tiny_with("code_dim = 64", "code_dim = 64\ncodebok = 3");
    let e = err_of(&text);
    assert!(e.contains("codebok"), "{e}");
    assert!(e.contains("vqvae"), "{e}");
    assert!(e.contains("unknown field"), "{e}");
}

#[test]
fn negative_size_is_named() {
    let text = tiny_with("hidden = 64", "hidden = -3");
    let e = err_of(&text);
    assert!(e.contains("vqvae.hidden"), "{e}");
    assert!(e.contains("-3"), "{e}");
}

#[test]
fn vocabulary_that_overflows_token_ids_is_refused() {
    let text = tiny_with("codebook_size = 512", "codebook_size = 65500");
    let e = err_of(&text);
    assert!(e.contains("vqvae.codebook_size"), "{e}");
    assert!(e.contains("65549"), "{e}");
}

#[test]
fn inconsistent_sizes_are_refused() {
    let e = err_of(&tiny_with("frame_size = 64", "frame_size = 66"));
    assert!(e.contains("data.frame_size") && e.contains("vqvae.downsample"), "{e}");
    let e = err_of(&tiny_with("heads = 4", "heads = 3"));
    assert!(e.contains("video_model.width"), "{e}");
    let e = err_of(&tiny_with("sample_steps = 10\n\n[video_model]", "sample_steps = 101\n\n[video_model]"));
    assert!(e.contains("diffusion.sample_steps"), "{e}");
    let e = err_of(&tiny_with("truncation = 0.5", "truncation = 1.5"));
    assert!(e.contains("diffusion.truncation"), "{e}");
    let e = err_of(&tiny_with("truncation = 0.5", "truncation = 0.5\naction_truncation = 0"));
    assert!(e.contains("diffusion.action_truncation"), "{e}");
}

#[test]
fn missing_key_and_bad_syntax_are_one_line() {
    let e = err_of(&tiny_with("commitment = 0.25\n", ""));
    assert!(e.contains("commitment"), "{e}");
    let broken = tiny_with("seed = 0", "seed = = 0");
    let line = 1 + broken.lines().position(|l| l == "seed = = 0").unwrap();
    let e = err_of(&broken);
    assert!(e.contains(&format!("line {line}:")), "{e}");
}

#[test]
fn unknown_preset_and_missing_file() {
    let e = Config::load("no/such/file.toml").unwrap_err().to_string();
    assert!(e.contains("no/such/file.toml"), "{e}");
    let e = Config::preset("huge").unwrap_err().to_string();
    assert!(e.contains("tiny"), "{e}");
}

#[test]
fn view_crop_and_action_execution_are_checked() {
    let e = err_of(&tiny_with("view_crop = 0.5417", "view_crop = 0"));
    assert!(e.contains("data.view_crop") && e.contains("[0.05, 1]"), "{e}");
    let e = err_of(&tiny_with("execute = 2", "execute = 5"));
    assert!(e.contains("eval.execute") && e.contains("actions.horizon = 4"), "{e}");
    let e = err_of(&tiny_with("proprio = true", "proprio = true\nproprio_dropout = 1.0"));
    assert!(e.contains("action_model.proprio_dropout") && e.contains("[0, 1)"), "{e}");
    let e = err_of(&tiny_with("proprio = true", "proprio = false\nproprio_dropout = 0.5"));
    assert!(e.contains("action_model.proprio_dropout") && e.contains("action_model.proprio = true"), "{e}");
    let c = Config::from_toml_str(&tiny_with("proprio = true", "proprio = true\nproprio_dropout = 0.5"), "x").unwrap();
    assert_eq!(c.action_model.proprio_dropout, 0.5);
    assert!(!c.to_toml().contains("proprio_dropout = 0.0"));
    let e = err_of(&tiny_with("history_input = true", "history_input = false"));
    assert!(e.contains("action_model.history_readout") && e.contains("history_input = true"), "{e}");
    let e = err_of(&tiny_with("history_readout = 32", "history_readout = 65"));
    assert!(e.contains("action_model.history_readout") && e.contains("vqvae.code_dim = 64"), "{e}");
    assert_eq!(Config::preset("tiny").unwrap().action_model.history_readout, 32);
    let off = Config::from_toml_str(&tiny_with("history_readout = 32\n", ""), "x").unwrap();
    assert_eq!(off.action_model.history_readout, 0);
    assert!(!off.to_toml().contains("history_readout"), "off: not serialised");
    let tiny = Config::preset("tiny").unwrap();
    assert_eq!(tiny.data.history_fill, HistoryFill::FirstFrame);
    assert!(tiny.to_toml().contains("history_fill = \"first_frame\""));
    let c = Config::from_toml_str(&tiny_with("history_fill = \"first_frame\"", "history_fill = \"zeros\""), "x").unwrap();
    assert_eq!(c.data.history_fill, HistoryFill::Zeros);
    assert!(!c.to_toml().contains("history_fill"), "zeros: not serialised");
    let e = err_of(&tiny_with("history_fill = \"first_frame\"", "history_fill = \"first\""));
    assert!(e.contains("history_fill") && e.contains("first_frame"), "{e}");
    let e = err_of(&tiny_with("action_decoding = \"sample\"", "action_decoding = \"greedy\""));
    assert!(e.contains("action_decoding") && e.contains("greedy"), "{e}");
    let c = Config::from_toml_str(&tiny_with("action_decoding = \"sample\"", "action_decoding = \"argmax\""), "x").unwrap();
    assert_eq!(c.eval.action_decoding, ActionDecoding::Argmax);
    let c = Config::from_toml_str(&tiny_with("action_decoding = \"sample\"", "action_decoding = \"median\""), "x").unwrap();
    assert_eq!(c.eval.action_decoding, ActionDecoding::Median);
    // configs written before these keys existed load with the paper's behaviour
    let old = tiny_with("view_crop = 0.5417\n", "").replace("action_decoding = \"sample\"\n", "").replace("execute = 2\n", "");
    let old = old.replace("history_skip = true\n", "").replace("cross_attend_z = true\n", "");
    let c = Config::from_toml_str(&old, "old.toml").unwrap();
    assert_eq!(
        (c.data.view_crop, c.eval.action_decoding, c.eval.execute, c.video_model.history_skip, c.action_model.cross_attend_z),
        (1.0, ActionDecoding::Sample, 1, false, false)
    );
    // tiny's p_θ2 reads z by cross-attention; the paper's holds z in its causal sequence
    assert!(tiny.action_model.cross_attend_z && tiny.to_toml().contains("cross_attend_z = true"));
    assert!(!Config::preset("paper").unwrap().action_model.cross_attend_z);
}

#[test]
fn learning_rate_schedules_follow_their_formulas() {
    let base = TrainConfig {
        batch_size: 1,
        lr: 1e-3,
        steps: 100,
        ema: 0.0,
        grad_clip: 1.0,
        checkpoint_every: 1,
        lr_schedule: LrSchedule::Constant,
        warmup_steps: 0,
        demos_per_task: None,
        aux_loss_weight: 0.0,
    };
    assert_eq!([base.lr_at(0), base.lr_at(99)], [1e-3, 1e-3]);
    let cosine = TrainConfig { lr_schedule: LrSchedule::Cosine, ..base.clone() };
    let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
    assert!(close(cosine.lr_at(0), 1e-3));
    assert!(close(cosine.lr_at(50), 0.5e-3), "half way is half the rate");
    assert!(close(cosine.lr_at(25), 1e-3 * (0.5 + 0.5 * std::f64::consts::FRAC_1_SQRT_2)));
    assert!(cosine.lr_at(99) < 1e-6 && cosine.lr_at(99) > 0.0, "the last step is near, not at, zero");
    let warm = TrainConfig { warmup_steps: 10, ..cosine.clone() };
    assert!(close(warm.lr_at(0), cosine.lr_at(0) / 10.0));
    assert!(close(warm.lr_at(4), cosine.lr_at(4) / 2.0));
    assert!(close(warm.lr_at(9), cosine.lr_at(9)), "the ramp ends at step warmup_steps");
    // in the TOML, validated, and absent from configs written before it existed
    let c = Config::from_toml_str(&tiny_with("[pretrain]\n", "[pretrain]\nlr_schedule = \"cosine\"\nwarmup_steps = 50\n"), "x").unwrap();
    assert_eq!((c.pretrain.lr_schedule, c.pretrain.warmup_steps), (LrSchedule::Cosine, 50));
    let paper = Config::preset("paper").unwrap();
    assert_eq!((paper.pretrain.lr_schedule, paper.finetune.lr_schedule), (LrSchedule::Constant, LrSchedule::Constant), "the paper's");
    assert_eq!((paper.pretrain.aux_loss_weight, paper.finetune.aux_loss_weight), (5e-4, 5e-4), "the official code's");
    let tiny = Config::preset("tiny").unwrap();
    assert_eq!((tiny.pretrain.aux_loss_weight, tiny.finetune.aux_loss_weight), (0.0, 0.0), "the VLB alone until measured");
    let e = err_of(&tiny_with("[pretrain]\n", "[pretrain]\naux_loss_weight = -1\n"));
    assert!(e.contains("pretrain.aux_loss_weight"), "{e}");
    let e = err_of(&tiny_with("[pretrain]\n", "[pretrain]\nwarmup_steps = 99999\n"));
    assert!(e.contains("pretrain.warmup_steps") && e.contains("pretrain.steps"), "{e}");
    let e = err_of(&tiny_with("[pretrain]\n", "[pretrain]\nlr_schedule = \"linear\"\n"));
    assert!(e.contains("lr_schedule") && e.contains("linear"), "{e}");
}

/// Every number in the `tiny` preset, set in turn to a value no key accepts
/// (a negative number; for reals also NaN), is refused with one line that
/// names its key.
#[test]
fn every_numeric_key_out_of_range_is_named() {
    fn numbers(v: &toml::Value, path: &str, out: &mut Vec<(String, bool)>) {
        match v {
            toml::Value::Table(t) => {
                t.iter().for_each(|(k, v)| numbers(v, &if path.is_empty() { k.clone() } else { format!("{path}.{k}") }, out))
            }
            toml::Value::Array(a) => a.iter().enumerate().for_each(|(i, v)| numbers(v, &format!("{path}[{i}]"), out)),
            toml::Value::Integer(_) => out.push((path.to_string(), false)),
            toml::Value::Float(_) => out.push((path.to_string(), true)),
            _ => {}
        }
    }
    fn set(v: &mut toml::Value, path: &str, to: toml::Value) {
        let (head, rest) = path.split_once('.').map_or((path, None), |(h, r)| (h, Some(r)));
        let (name, index) = match head.split_once('[') {
            Some((n, i)) => (n, Some(i.trim_end_matches(']').parse::<usize>().unwrap())),
            None => (head, None),
        };
        let mut slot = v.get_mut(name).unwrap();
        if let Some(i) = index {
            slot = &mut slot.as_array_mut().unwrap()[i];
        }
        match rest {
            Some(r) => set(slot, r, to),
            None => *slot = to,
        }
    }
    let base: toml::Value = toml::from_str(tiny_text()).unwrap();
    let mut keys = Vec::new();
    numbers(&base, "", &mut keys);
    assert!(keys.len() > 40, "{} numeric keys", keys.len());
    let mut tried = 0;
    for (key, real) in &keys {
        let bad: Vec<toml::Value> =
            if *real { vec![toml::Value::Float(-1.0), toml::Value::Float(f64::NAN)] } else { vec![toml::Value::Integer(-1)] };
        for b in bad {
            let mut v = base.clone();
            set(&mut v, key, b.clone());
            let e = err_of(&toml::to_string(&v).unwrap());
            let named = key.split('[').next().unwrap();
            assert!(e.contains(named), "{key} = {b}: the error does not name it: {e}");
            tried += 1;
        }
    }
    eprintln!("{tried} out-of-range values over {} numeric keys, each refused naming its key", keys.len());
}

#[test]
fn shift_augmentation_is_off_unless_asked_and_checked() {
    assert_eq!(Config::preset("paper").unwrap().data.shift_augment, None);
    assert_eq!(Config::preset("tiny").unwrap().data.shift_augment, Some(ShiftAugment { copies: 4, pixels: 4 }));
    let with = |table: &str| tiny_with("[data.shift_augment]\ncopies = 4\npixels = 4\n", &format!("[data.shift_augment]\n{table}\n"));
    let c = Config::from_toml_str(&with("copies = 3\npixels = 4"), "x").unwrap();
    assert_eq!(c.data.shift_augment, Some(ShiftAugment { copies: 3, pixels: 4 }));
    assert_eq!(Config::from_toml_str(&c.to_toml(), "x").unwrap(), c, "it round-trips");
    let plain = Config::preset("paper").unwrap();
    assert!(!plain.to_toml().contains("shift_augment"), "left out when off, so older configs keep their hash");
    for (table, key, says) in [
        ("copies = 0\npixels = 4", "data.shift_augment.copies", "at least 1"),
        ("copies = 2\npixels = 0", "data.shift_augment.pixels", "at least 1"),
        ("copies = 2\npixels = 16", "data.shift_augment.pixels", "below a quarter of data.frame_size (64)"),
    ] {
        let e = err_of(&with(table));
        assert!(e.contains(key) && e.contains(says), "{table}: {e}");
    }
    let e = err_of(&with("copies = 2"));
    assert!(e.contains("pixels"), "{e}");
}

/// A fresh folder for config files of one test.
fn scratch(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("vpdd-config-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn sets(s: &[&str]) -> Vec<Override> {
    s.iter().map(|s| s.parse().unwrap()).collect()
}

#[test]
fn a_file_on_a_base_is_the_base_with_its_differences() {
    let d = scratch("base");
    std::fs::write(d.join("mine.toml"), "base = \"tiny\"\nname = \"mine\"\n[finetune]\nsteps = 1234\n[data.shift_augment]\ncopies = 2\n")
        .unwrap();
    // A chain: a file on a file on the preset, the nearer layer winning.
    std::fs::write(d.join("top.toml"), "base = \"mine.toml\"\nseed = 7\n[finetune]\nlr = 1e-4\n").unwrap();
    let mut want = Config::preset("tiny").unwrap();
    want.name = "mine".into();
    want.finetune.steps = 1234;
    want.data.shift_augment.as_mut().unwrap().copies = 2;
    assert_eq!(Config::load(d.join("mine.toml").to_str().unwrap()).unwrap(), want);
    want.seed = 7;
    want.finetune.lr = 1e-4;
    assert_eq!(Config::load(d.join("top.toml").to_str().unwrap()).unwrap(), want);
}

#[test]
fn bad_bases_are_one_line_naming_base() {
    let d = scratch("badbase");
    let one_line = |file: &str, text: &str| {
        std::fs::write(d.join(file), text).unwrap();
        let e = Config::load(d.join(file).to_str().unwrap()).unwrap_err().to_string();
        assert_eq!(e.lines().count(), 1, "{e}");
        e
    };
    let e = one_line("loop.toml", "base = \"loop.toml\"\n");
    assert!(e.contains("base") && e.contains("chain"), "{e}");
    let e = one_line("nowhere.toml", "base = \"huge\"\n");
    assert!(e.contains("base") && e.contains("huge") && e.contains("tiny"), "{e}");
    let e = one_line("number.toml", "base = 3\n");
    assert!(e.contains("base"), "{e}");
    // What the layer gives is validated like a whole file.
    let e = one_line("typo.toml", "base = \"tiny\"\n[finetune]\nstep = 3\n");
    assert!(e.contains("step") && e.contains("unknown field"), "{e}");
    let e = one_line("range.toml", "base = \"tiny\"\n[vqvae]\nhidden = -3\n");
    assert!(e.contains("vqvae.hidden"), "{e}");
}

#[test]
fn set_edits_one_key_of_any_type() {
    let got = Config::load_with(
        "tiny",
        &sets(&[
            "finetune.steps=777",
            "finetune.lr_schedule=constant",
            "eval.action_decoding = \"argmax\"",
            "data.tasks=[\"reach-v3\"]",
            "seed=5",
            "diffusion.action_truncation=0.88",
        ]),
    )
    .unwrap();
    let mut want = Config::preset("tiny").unwrap();
    want.finetune.steps = 777;
    assert_eq!(want.finetune.lr_schedule, LrSchedule::Cosine, "the edit must change something");
    want.finetune.lr_schedule = LrSchedule::Constant;
    want.eval.action_decoding = ActionDecoding::Argmax;
    want.data.tasks = vec!["reach-v3".into()];
    want.seed = 5;
    assert_eq!(want.diffusion.action_truncation, None, "tiny samples every position at one r");
    want.diffusion.action_truncation = Some(0.88);
    assert_eq!(got, want);
    // The same edits on a loaded config.
    assert_eq!(Config::preset("tiny").unwrap().with_overrides(&sets(&["finetune.steps=777"])).unwrap().finetune.steps, 777);
}

#[test]
fn bad_sets_are_one_line_naming_the_key() {
    let err = |s: &[&str]| {
        let e = Config::load_with("tiny", &sets(s)).unwrap_err().to_string();
        assert_eq!(e.lines().count(), 1, "{e}");
        e
    };
    let e = err(&["finetun.steps=3"]);
    assert!(e.contains("finetun") && e.contains("unknown field"), "{e}");
    let e = err(&["finetune.steps=many"]);
    assert!(e.contains("finetune.steps"), "{e}");
    let e = err(&["seed.x=1"]);
    assert!(e.contains("seed") && e.contains("not a section"), "{e}");
    let e = err(&["vqvae.hidden=-3"]);
    assert!(e.contains("vqvae.hidden"), "{e}");
    for bad in ["steps", ".x=1", "a..b=1", "=3"] {
        let e = bad.parse::<Override>().unwrap_err();
        assert!(e.contains(bad) || e.contains("section.key"), "{bad}: {e}");
    }
}

/// `data.cameras`: the views stack along the token grid's h and the frame's
/// bytes; the first view is `data.camera`, and no camera is named twice.
#[test]
fn cameras_stack_views_and_bad_lists_are_named() {
    let mut c = Config::preset("tiny").unwrap();
    let one = (c.token_grid(), c.data.frame_bytes());
    assert_eq!((c.data.views(), c.data.cameras()), (1, vec!["corner2".to_string()]));
    c.data.cameras = vec!["corner2".into(), "corner".into()];
    Config::from_toml_str(&c.to_toml(), "test").unwrap();
    assert_eq!(c.token_grid(), [one.0[0], 2 * one.0[1], one.0[2]]);
    assert_eq!((c.data.views(), c.data.frame_bytes()), (2, 2 * one.1));
    let back = Config::from_toml_str(&c.to_toml(), "x").unwrap();
    assert_eq!(back.data.cameras(), c.data.cameras(), "round trip");
    assert!(!Config::preset("tiny").unwrap().to_toml().contains("cameras"), "a one-view config does not name the list");
    c.data.cameras = vec!["corner".into(), "corner2".into()];
    let e = Config::from_toml_str(&c.to_toml(), "test").unwrap_err().to_string();
    assert!(e.contains("data.cameras") && e.contains("data.camera"), "{e}");
    c.data.cameras = vec!["corner2".into(), "corner".into(), "corner".into()];
    let e = Config::from_toml_str(&c.to_toml(), "test").unwrap_err().to_string();
    assert!(e.contains("data.cameras") && e.contains("twice"), "{e}");
}

/// A config file of the repository's `configs/` folder, loaded as a user would.
fn shipped_config(file: &str) -> Config {
    Config::load(&format!("{}/../../configs/{file}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

#[test]
fn the_shifts_config_is_tiny_on_the_papers_two_shifted_tasks() {
    let shifts = shipped_config("shifts.toml");
    let mut want = Config::preset("tiny").unwrap();
    want.name = "shifts".into();
    want.data.tasks = vec!["button-press-v3".into(), "handle-press-v3".into()];
    want.eval.episodes_per_task = 20;
    want.eval.processes = 20;
    assert_eq!(shifts, want);
}
