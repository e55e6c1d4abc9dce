//! Video-MTDT as a closed-loop policy (the paper's Decision Transformer
//! baseline): the last clip is encoded by the same VQ-VAE as VPDD's, the
//! network decodes the H planned actions token by token, and the evaluation
//! loop executes them as it does VPDD's. It imagines no future.

use crate::policy::{decode_plan, history_codes, proprio_tensor, require_frames_of, require_trained_on};
use crate::Decision;
use anyhow::{bail, ensure, Context, Result};
use std::path::Path;
use tch::{nn, Device, Kind};
use vpdd_config::Config;
use vpdd_data::ActionTokenizer;
use vpdd_models::checkpoint::{read_state, stage_file, EMA_FILE};
use vpdd_models::mtdt::{VideoMtdt, STAGE};
use vpdd_models::vqvae::TrainedVqVae;
use vpdd_text::Instructions;

pub struct MtdtPolicy {
    pub config: Config,
    pub vqvae: TrainedVqVae,
    pub model: VideoMtdt,
    pub tokenizer: ActionTokenizer,
    pub instructions: Instructions,
    _weights: nn::VarStore,
}

impl MtdtPolicy {
    /// Video-MTDT as trained in `dir` (`vpdd baseline mtdt train`; EMA
    /// weights), checked to belong to `vqvae`, `config` and `instructions`.
    pub fn load(config: &Config, vqvae: TrainedVqVae, dir: &Path, instructions: Instructions) -> Result<Self> {
        require_frames_of(&vqvae, config)?;
        let state = read_state(dir)?;
        if state.stage != STAGE {
            bail!("{} holds a {} checkpoint, not Video-MTDT's ({STAGE})", dir.display(), state.stage);
        }
        let inputs = &state.inputs;
        vpdd_models::gpt2::require_acting_config("Video-MTDT", dir, inputs, config)?;
        require_trained_on("Video-MTDT", dir, inputs, &vqvae, &instructions)?;
        let dim = inputs["language"]["dim"].as_i64().context("state.json: language.dim")?;
        let proprio_dims = inputs["proprio_dims"].as_i64().unwrap_or(0);
        let mut vs = nn::VarStore::new(vqvae.vs.device());
        let codebook = vqvae.model.codebook.embeddings.detach();
        let model = VideoMtdt::new(&vs.root(), config, &codebook, dim, proprio_dims);
        vpdd_models::checkpoint::load(&mut vs, &stage_file(dir, &state, EMA_FILE))?;
        vs.freeze();
        let tokenizer = ActionTokenizer::load(&dir.join("actions.json"))?;
        Ok(Self { config: config.clone(), vqvae, model, tokenizer, instructions, _weights: vs })
    }

    /// One decision per history clip, batched; see [`crate::Policy::act`].
    pub fn act(&self, histories: &[Vec<u8>], proprio: &[Vec<f32>], instructions: &[&str]) -> Result<Vec<Decision>> {
        ensure!(histories.len() == instructions.len() && !histories.is_empty(), "one instruction per history, at least one");
        let _guard = tch::no_grad_guard();
        let dev = self.vqvae.vs.device();
        let proprio = proprio_tensor(proprio, histories.len(), self.model.proprio_dims() as usize, dev)?;
        let history = history_codes(&self.vqvae, histories)?;
        let language = self.instructions.batch(instructions, dev)?;
        let _precision = vpdd_models::precision::products_in(self.config.precision);
        let bins = self.model.decode(&history, &language, proprio.as_ref());
        let bins = Vec::<i64>::try_from(bins.to_device(Device::Cpu).to_kind(Kind::Int64).flatten(0, -1))?;
        bins.chunks(self.model.action_tokens() as usize)
            .map(|row| {
                let bins: Vec<u16> = row.iter().map(|&b| b as u16).collect();
                let plan = decode_plan(&self.tokenizer, &bins)?;
                Ok(Decision { action: plan[0].clone(), plan, imagined: Vec::new() })
            })
            .collect()
    }

    /// Video-MTDT of random weights at `config`'s sizes over `policy`'s
    /// VQ-VAE, tokenizer and instructions (tests and benchmarks).
    pub fn random_beside(policy: crate::Policy) -> Self {
        let crate::Policy { config, vqvae, tokenizer, instructions, .. } = policy;
        let vs = nn::VarStore::new(vqvae.vs.device());
        let codebook = vqvae.model.codebook.embeddings.detach();
        let proprio = crate::policy::meta_world_proprio_dims(&config);
        let model = VideoMtdt::new(&vs.root(), &config, &codebook, instructions.dim, proprio);
        Self { config, vqvae, model, tokenizer, instructions, _weights: vs }
    }
}
