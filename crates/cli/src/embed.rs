//! `vpdd embed`: instructions through the language encoder.

use anyhow::{ensure, Result};
use clap::Args;
use std::path::PathBuf;
use vpdd_text::{cosine_similarities, embed_instructions_with_status, CacheUse, EncoderChoice, TextEncoder};

/// Which language encoder to use: the embedded MiniLM unless CLIP weights are given.
#[derive(Args, Debug, Clone)]
pub struct EncoderArgs {
    /// CLIP text-encoder weights (OpenAI layout, safetensors); without it, the embedded MiniLM.
    #[arg(long)]
    clip: Option<PathBuf>,
    /// CLIP's tokenizer.json (default: tokenizer.json beside the weights).
    #[arg(long)]
    clip_tokenizer: Option<PathBuf>,
    /// A folder with MiniLM's model.safetensors, tokenizer.json and config.json (default: .venv/share/vpdd/minilm).
    #[arg(long)]
    minilm: Option<PathBuf>,
}

impl EncoderArgs {
    pub fn choice(&self) -> EncoderChoice {
        EncoderChoice { clip_weights: self.clip.clone(), clip_tokenizer: self.clip_tokenizer.clone(), minilm_dir: self.minilm.clone() }
    }

    pub fn load(&self) -> Result<TextEncoder> {
        Ok(TextEncoder::from_config_or_default(&self.choice())?)
    }
}

#[derive(Args, Debug)]
pub struct EmbedArgs {
    /// Sentences to embed; prints each embedding and their pairwise cosine similarities.
    texts: Vec<String>,
    /// Embed every instruction of this dataset into its cache (instructions.safetensors).
    #[arg(long)]
    dataset: Option<PathBuf>,
    #[command(flatten)]
    encoder: EncoderArgs,
    /// Print whole embeddings (default: the first 8 values).
    #[arg(long)]
    full: bool,
}

impl EmbedArgs {
    pub fn run(self) -> Result<()> {
        ensure!(!self.texts.is_empty() || self.dataset.is_some(), "give sentences to embed, or --dataset DIR");
        let encoder = self.encoder.load()?;
        println!("encoder {} ({} dims)", encoder.id(), encoder.dim());
        if let Some(dir) = &self.dataset {
            let (map, cache) = embed_instructions_with_status(dir, &encoder)?;
            let how = match cache {
                CacheUse::Reused => "the cache was up to date".to_string(),
                CacheUse::Written { replaced: None } => "cache written".to_string(),
                CacheUse::Written { replaced: Some(why) } => format!("cache rewritten ({why})"),
            };
            println!("{}: {} instructions embedded, {how}", dir.display(), map.len());
        }
        if self.texts.is_empty() {
            return Ok(());
        }
        let texts: Vec<&str> = self.texts.iter().map(String::as_str).collect();
        let e = encoder.embed(&texts)?;
        let rows: Vec<Vec<f32>> = Vec::<Vec<f32>>::try_from(&e)?;
        let shown = if self.full { encoder.dim() } else { 8.min(encoder.dim()) };
        for (i, (text, row)) in texts.iter().zip(&rows).enumerate() {
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            let values: Vec<String> = row[..shown].iter().map(|v| format!("{v:.4}")).collect();
            let more = if shown < row.len() { ", …" } else { "" };
            println!("[{i}] {text:?} (norm {norm:.3}): [{}{more}]", values.join(", "));
        }
        if rows.len() >= 2 {
            let sims = Vec::<Vec<f32>>::try_from(&cosine_similarities(&e))?;
            println!("\ncosine similarity");
            println!("     {}", (0..rows.len()).map(|j| format!("{:>6}", format!("[{j}]"))).collect::<String>());
            for (i, row) in sims.iter().enumerate() {
                println!("{:>4} {}", format!("[{i}]"), row.iter().map(|s| format!("{s:>6.3}")).collect::<String>());
            }
        }
        Ok(())
    }
}
