//! Range and consistency checks. Each failure names one key.

use crate::{ActionLayout, Config, TrainConfig};

type Check = Result<(), (String, String)>;

fn fail(key: &str, reason: impl Into<String>) -> Check {
    Err((key.to_string(), reason.into()))
}

fn at_least(key: &str, value: u64, min: u64) -> Check {
    if value < min {
        return fail(key, format!("is {value}, must be at least {min}"));
    }
    Ok(())
}

fn in_range(key: &str, value: f64, lo: f64, hi: f64, what: &str) -> Check {
    if !value.is_finite() || value < lo || value > hi {
        return fail(key, format!("is {value}, must be {what}"));
    }
    Ok(())
}

fn divides(key: &str, value: u32, by: u32, by_key: &str) -> Check {
    if by == 0 || value % by != 0 {
        return fail(key, format!("is {value}, must be a multiple of {by_key} = {by}"));
    }
    Ok(())
}

fn train(section: &str, t: &TrainConfig) -> Check {
    let key = |k: &str| format!("{section}.{k}");
    at_least(&key("batch_size"), t.batch_size.into(), 1)?;
    in_range(&key("lr"), t.lr, f64::MIN_POSITIVE, 1.0, "in (0, 1]")?;
    at_least(&key("steps"), t.steps, 1)?;
    in_range(&key("ema"), t.ema, 0.0, 0.999999, "in [0, 1)")?;
    in_range(&key("grad_clip"), t.grad_clip, f64::MIN_POSITIVE, f64::MAX, "positive")?;
    at_least(&key("checkpoint_every"), t.checkpoint_every, 1)?;
    if let Some(n) = t.demos_per_task {
        at_least(&key("demos_per_task"), n.into(), 1)?;
    }
    in_range(&key("aux_loss_weight"), t.aux_loss_weight, 0.0, 1e6, "in [0, 1e6]")?;
    if t.warmup_steps >= t.steps {
        return fail(&key("warmup_steps"), format!("is {}, must be below {} = {}", t.warmup_steps, key("steps"), t.steps));
    }
    Ok(())
}

impl Config {
    pub(crate) fn validate(&self) -> Check {
        if self.name.trim().is_empty() {
            return fail("name", "must not be empty");
        }
        self.validate_data()?;
        self.validate_actions()?;
        self.validate_vqvae()?;
        self.validate_diffusion()?;
        self.validate_models()?;
        train("pretrain", &self.pretrain)?;
        train("finetune", &self.finetune)?;
        self.validate_eval()
    }

    fn validate_data(&self) -> Check {
        let d = &self.data;
        if d.tasks.is_empty() {
            return fail("data.tasks", "must name at least one task (or mt10 / mt50)");
        }
        at_least("data.demos_per_task", d.demos_per_task.into(), 1)?;
        at_least("data.frame_size", d.frame_size.into(), 8)?;
        at_least("data.clip_frames", d.clip_frames.into(), 1)?;
        if d.camera.trim().is_empty() {
            return fail("data.camera", "must not be empty");
        }
        if !d.cameras.is_empty() {
            if d.cameras[0] != d.camera {
                return fail(
                    "data.cameras",
                    format!("starts with `{}`, but data.camera is `{}`: the first view is data.camera", d.cameras[0], d.camera),
                );
            }
            if let Some(i) = (1..d.cameras.len()).find(|&i| d.cameras[..i].contains(&d.cameras[i]) || d.cameras[i].trim().is_empty()) {
                return fail("data.cameras", format!("names `{}` twice or empty: each view is a different camera", d.cameras[i]));
            }
        }
        in_range("data.view_crop", d.view_crop, 0.05, 1.0, "in [0.05, 1]")?;
        in_range("data.action_noise", d.action_noise, 0.0, 10.0, "in [0, 10]")?;
        at_least("data.max_episode_steps", d.max_episode_steps.into(), 1)?;
        at_least("data.future_gap", d.future_gap.into(), 1)?;
        if let Some(n) = d.demo_length {
            if n == 0 || n > d.max_episode_steps {
                return fail("data.demo_length", format!("is {n}, must be in 1..=data.max_episode_steps ({})", d.max_episode_steps));
            }
        }
        if let Some(a) = d.shift_augment {
            at_least("data.shift_augment.copies", a.copies.into(), 1)?;
            at_least("data.shift_augment.pixels", a.pixels.into(), 1)?;
            if a.pixels >= d.frame_size / 4 {
                return fail(
                    "data.shift_augment.pixels",
                    format!("is {}, must be below a quarter of data.frame_size ({})", a.pixels, d.frame_size),
                );
            }
        }
        Ok(())
    }

    fn validate_actions(&self) -> Check {
        let a = &self.actions;
        if a.layout == ActionLayout::Bins {
            at_least("actions.dims", a.dims.into(), 1)?;
            at_least("actions.bins", a.bins.into(), 2)?;
        }
        at_least("actions.horizon", a.horizon.into(), 1)
    }

    fn validate_vqvae(&self) -> Check {
        let (d, v) = (&self.data, &self.vqvae);
        at_least("vqvae.codebook_size", v.codebook_size.into(), 2)?;
        at_least("vqvae.code_dim", v.code_dim.into(), 1)?;
        at_least("vqvae.hidden", v.hidden.into(), 1)?;
        for (i, f) in v.downsample.iter().enumerate() {
            if !f.is_power_of_two() {
                return fail(&format!("vqvae.downsample[{i}]"), format!("is {f}, must be a power of two"));
            }
        }
        divides("data.clip_frames", d.clip_frames, v.downsample[0], "vqvae.downsample[0]")?;
        divides("data.frame_size", d.frame_size, v.downsample[1], "vqvae.downsample[1]")?;
        divides("data.frame_size", d.frame_size, v.downsample[2], "vqvae.downsample[2]")?;
        in_range("vqvae.ema_decay", v.ema_decay, 0.0, 0.999999, "in [0, 1)")?;
        in_range("vqvae.commitment", v.commitment, 0.0, 100.0, "in [0, 100]")?;
        at_least("vqvae.batch_size", v.batch_size.into(), 1)?;
        in_range("vqvae.lr", v.lr, f64::MIN_POSITIVE, 1.0, "in (0, 1]")?;
        at_least("vqvae.steps", v.steps, 1)?;
        // Token ids are stored as u16: the whole unified vocabulary must fit.
        let vocab = self.vocab();
        if vocab.size() > u16::MAX as usize + 1 {
            return fail(
                "vqvae.codebook_size",
                format!(
                    "{} video codes + {} action bins + [MASK] = {} ids do not fit the u16 token ids (at most 65536)",
                    vocab.video,
                    vocab.action,
                    vocab.size()
                ),
            );
        }
        Ok(())
    }

    fn validate_diffusion(&self) -> Check {
        let df = &self.diffusion;
        at_least("diffusion.timesteps", df.timesteps.into(), 2)?;
        let [a1, ak] = df.alpha_bar;
        let [g1, gk] = df.gamma_bar;
        in_range("diffusion.alpha_bar[0]", a1, f64::MIN_POSITIVE, 1.0, "in (0, 1]")?;
        in_range("diffusion.alpha_bar[1]", ak, f64::MIN_POSITIVE, a1, "in (0, alpha_bar[0]]: ᾱ decreases with k")?;
        in_range("diffusion.gamma_bar[0]", g1, 0.0, 1.0, "in [0, 1)")?;
        in_range("diffusion.gamma_bar[1]", gk, g1, 0.999999999, "in [gamma_bar[0], 1): γ̄ increases with k")?;
        // Both are linear in k, so checking the ends covers every k.
        if a1 + g1 >= 1.0 || ak + gk >= 1.0 {
            return fail(
                "diffusion.gamma_bar",
                "ᾱ + γ̄ must stay below 1 at every k (the rest is the replace mass β̄, which must not vanish)",
            );
        }
        in_range("diffusion.truncation", df.truncation, f64::MIN_POSITIVE, 1.0, "in (0, 1]")?;
        if let Some(r) = df.action_truncation {
            in_range("diffusion.action_truncation", r, f64::MIN_POSITIVE, 1.0, "in (0, 1]")?;
        }
        if df.sample_steps == 0 || df.sample_steps > df.timesteps {
            return fail("diffusion.sample_steps", format!("is {}, must be in 1..={}", df.sample_steps, df.timesteps));
        }
        Ok(())
    }

    fn validate_models(&self) -> Check {
        let vm = &self.video_model;
        at_least("video_model.latents", vm.latents.into(), 1)?;
        at_least("video_model.blocks", vm.blocks.into(), 1)?;
        at_least("video_model.heads", vm.heads.into(), 1)?;
        match vm.head_dim {
            Some(d) => at_least("video_model.head_dim", d.into(), 1)?,
            None => divides("video_model.width", vm.width, vm.heads, "video_model.heads")?,
        }
        let am = &self.action_model;
        at_least("action_model.layers", am.layers.into(), 1)?;
        at_least("action_model.heads", am.heads.into(), 1)?;
        at_least("action_model.inner", am.inner.into(), 1)?;
        divides("action_model.width", am.width, am.heads, "action_model.heads")?;
        if am.frame_keypoints > 256 {
            return fail("action_model.frame_keypoints", format!("is {}, must be at most 256 (0: off)", am.frame_keypoints));
        }
        if !(0.0..1.0).contains(&am.proprio_dropout) {
            return fail("action_model.proprio_dropout", format!("is {}, must be in [0, 1)", am.proprio_dropout));
        }
        if am.history_readout > 0 && !am.history_input {
            return fail(
                "action_model.history_readout",
                "needs action_model.history_input = true (the read-out is of the history's code vectors)",
            );
        }
        if am.history_readout > self.vqvae.code_dim {
            return fail(
                "action_model.history_readout",
                format!("is {}, must be at most vqvae.code_dim = {} (0: off)", am.history_readout, self.vqvae.code_dim),
            );
        }
        if am.proprio_dropout > 0.0 && !am.proprio {
            return fail("action_model.proprio_dropout", "needs action_model.proprio = true (there is nothing to leave out)");
        }
        Ok(())
    }

    fn validate_eval(&self) -> Check {
        let df = &self.diffusion;
        let e = &self.eval;
        at_least("eval.episodes_per_task", e.episodes_per_task.into(), 1)?;
        at_least("eval.max_steps", e.max_steps.into(), 1)?;
        at_least("eval.processes", e.processes.into(), 1)?;
        if e.sample_steps == 0 || e.sample_steps > df.timesteps {
            return fail("eval.sample_steps", format!("is {}, must be in 1..={}", e.sample_steps, df.timesteps));
        }
        if e.execute == 0 || e.execute > self.actions.horizon {
            return fail("eval.execute", format!("is {}, must be in 1..=actions.horizon = {}", e.execute, self.actions.horizon));
        }
        Ok(())
    }
}
