//! `vpdd experiment unseen-tasks` (issue 13, B): the paper's "generalize to
//! unseen tasks", on the shared machinery of the few-demos experiment.

use super::*;

/// `vpdd experiment unseen-tasks` (issue 13, B; the paper's "generalize to
/// unseen tasks"): p_θ1 pre-trained on actionless video of every task but
/// the unseen ones, p_θ2 fine-tuned on demos of the unseen tasks, against the
/// oracle whose p_θ1 also saw video of the unseen tasks. The one VQ-VAE is
/// trained on the seen tasks' video (and the human clips) only, so that only
/// p_θ1 differs between the two.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnseenTasksSpec {
    /// The config every cell starts from (a preset, or a file beside the experiment file).
    pub config: String,
    /// The tasks fine-tuned on and evaluated.
    pub unseen: Vec<String>,
    /// The tasks whose actionless video pre-trains p_θ1 (names or mt10 /
    /// mt50); the unseen ones are left out of them, but for the oracle.
    pub pretrain_tasks: Vec<String>,
    /// Actionless episodes per pre-training task.
    pub per_task: u32,
    /// Also pre-train on the sample human videos (or those of `--videos`).
    #[serde(default)]
    pub human: bool,
    pub demos_per_task: u32,
    pub episodes_per_task: u32,
}

impl UnseenTasksSpec {
    pub fn load(path: &Path) -> Result<Self> {
        let spec: Self = read_experiment_file(path)?;
        spec.check().with_context(|| format!("{}", path.display()))?;
        Ok(spec)
    }

    /// The unseen tasks, and the pre-training tasks without them.
    pub fn task_split(&self) -> Result<(Vec<String>, Vec<String>)> {
        let unseen = vpdd_sim::tasks::expand(&self.unseen).map_err(anyhow::Error::msg)?;
        let seen = vpdd_sim::tasks::expand(&self.pretrain_tasks)
            .map_err(anyhow::Error::msg)?
            .into_iter()
            .filter(|t| !unseen.contains(t))
            .collect();
        Ok((unseen, seen))
    }

    pub fn check(&self) -> Result<()> {
        let (unseen, seen) = self.task_split()?;
        if unseen.is_empty() || seen.is_empty() {
            bail!("unseen and pretrain_tasks must each leave at least one task ({} unseen, {} seen)", unseen.len(), seen.len());
        }
        if self.per_task == 0 || self.demos_per_task == 0 || self.episodes_per_task == 0 {
            bail!("per_task, demos_per_task and episodes_per_task must each be at least 1");
        }
        Ok(())
    }

    pub fn base_config(&self, path: &Path) -> Result<Config> {
        let mut c = config_beside(path, &self.config)?;
        c.data.tasks = self.unseen.clone();
        c.data.demos_per_task = self.demos_per_task;
        c.eval.episodes_per_task = self.episodes_per_task;
        Ok(c)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct UnseenResults {
    pub spec: UnseenTasksSpec,
    pub config_hash: String,
    pub tasks: Vec<String>,
    /// `unseen`, then `oracle`.
    pub cells: Vec<CellResult>,
    pub shared_cpu_minutes: f64,
}

/// The two variants of the unseen-tasks experiment, in order.
pub const UNSEEN_VARIANTS: [(&str, &str); 2] =
    [("unseen", "p_θ1 pre-trained without the unseen tasks"), ("oracle", "p_θ1 pre-trained on every task (oracle)")];

pub fn run_unseen_tasks(spec: &UnseenTasksSpec, base: &Config, opts: &ExperimentOptions) -> Result<UnseenResults> {
    spec.check()?;
    let out = &opts.out;
    open_experiment(out, base, spec)?;
    let (unseen, seen) = spec.task_split()?;
    eprintln!(
        "vpdd experiment unseen-tasks: {} unseen tasks, p_θ1 on {} others; config hash {} in {}",
        unseen.len(),
        seen.len(),
        Config::hash_of(base),
        out.display()
    );
    let p = |n: &str| out.join(n);
    let mut st = Stages::open(out);
    stages::collect(&mut st, "collect", &vpdd_sim::CollectOptions::from_config(base, p("demos")), true)?;
    stages::collect(&mut st, "collect held-out", &heldout_collect(base, p("heldout")), false)?;
    stages::collect(&mut st, "collect actionless seen", &actionless_collect(base, seen, spec.per_task, &p("actionless-seen")), false)?;
    stages::collect(
        &mut st,
        "collect actionless unseen",
        &actionless_collect(base, unseen.clone(), spec.per_task, &p("actionless-unseen")),
        false,
    )?;
    let mut clip_sets = vec![p("actionless-seen")];
    if spec.human {
        stages::ingest(&mut st, base, &human_videos(&opts.videos)?, &p("human"), opts.progress)?;
        clip_sets.push(p("human"));
    }
    let vqvae = stages::vqvae(&mut st, base, &clip_sets, &p("vqvae"), opts.progress)?;
    let mut sets = vec![(p("demos"), p("tokens"), Clips::EveryStep)];
    sets.push((p("actionless-seen"), p("actionless-seen-tokens"), Clips::EveryStep));
    sets.push((p("actionless-unseen"), p("actionless-unseen-tokens"), Clips::EveryStep));
    if spec.human {
        sets.push((p("human"), p("human-tokens"), Clips::Every8));
    }
    for (source, tokens, clips) in &sets {
        stages::encode(&mut st, base, &vqvae, source, tokens, *clips, opts.progress)?;
    }
    let tokens: Vec<PathBuf> = sets.iter().map(|s| s.1.clone()).collect();
    let encoder = TextEncoder::from_config_or_default(&opts.encoder)?;
    let instructions = instructions_of(&encoder, &tokens, &[])?;
    let shared_cpu = cpu_minutes(&st.records, &st.touched.iter().map(String::as_str).collect::<Vec<_>>());
    let human = if spec.human { vec![p("human-tokens")] } else { vec![] };
    let without = [vec![p("actionless-seen-tokens")], human.clone()].concat();
    let with_all = [vec![p("actionless-seen-tokens"), p("actionless-unseen-tokens")], human].concat();
    let (vqvae_dir, heldout, demos) = (p("vqvae"), p("heldout"), p("demos"));
    let shared = CellShared {
        vqvae: &vqvae,
        vqvae_dir: &vqvae_dir,
        heldout: &heldout,
        demos: &demos,
        instructions: &instructions,
        encoder: &encoder,
    };
    let parallel = opts.parallel.unwrap_or(base.eval.processes as usize);
    let mut r = UnseenResults {
        spec: spec.clone(),
        config_hash: Config::hash_of(base),
        tasks: unseen,
        cells: Vec::new(),
        shared_cpu_minutes: shared_cpu,
    };
    for ((name, describe), pretrain_tokens) in UNSEEN_VARIANTS.iter().zip([&without, &with_all]) {
        eprintln!("cell {name}: {describe}");
        let mut c = base.clone();
        c.name = format!("{}-{name}", base.name);
        let mut cell = run_cell(&c, (out, name), CellPretrain::On(pretrain_tokens), &tokens[..1], &shared, parallel, opts.progress)?;
        cell.variant = name.to_string();
        r.cells.push(cell);
        vpdd_data::atomic::write(&out.join("results.json"), serde_json::to_string_pretty(&r)?.as_bytes())?;
        vpdd_data::atomic::write(&out.join("results.md"), unseen_markdown(&r).as_bytes())?;
    }
    eprintln!("  results: {}", out.join("results.md").display());
    Ok(r)
}

/// Success per unseen task of both variants, and the gap between them.
pub fn unseen_markdown(r: &UnseenResults) -> String {
    let mut md = format!(
        "# Experiment: unseen tasks (config hash `{}`)\n\nSuccess over {} episodes per task, Wilson 95 % intervals; p_θ2 fine-tuned on {} demos per task.\n\n| p_θ1 |",
        r.config_hash, r.spec.episodes_per_task, r.spec.demos_per_task
    );
    for t in &r.tasks {
        md += &format!(" {t} |");
    }
    md += " mean | CPU min |\n|---|";
    md += &"---:|".repeat(r.tasks.len() + 2);
    md += "\n";
    for c in &r.cells {
        let describe = UNSEEN_VARIANTS.iter().find(|v| v.0 == c.variant).map_or(c.variant.as_str(), |v| v.1);
        md += &format!("| {describe} |");
        for t in &r.tasks {
            md += &match c.eval.tasks.iter().find(|x| &x.task == t) {
                Some(x) => format!(" {} |", percent(x.successes, x.episodes)),
                None => " — |".into(),
            };
        }
        md += &format!(" {} | {:.1} |\n", percent(c.eval.mean.successes, c.eval.mean.episodes), c.cpu_minutes);
    }
    if let [u, o] = &r.cells[..] {
        md += "| gap (oracle − unseen), points |";
        for t in &r.tasks {
            let rate = |c: &CellResult| c.eval.tasks.iter().find(|x| &x.task == t).map_or(f64::NAN, |x| x.rate);
            md += &format!(" {:+.0} |", 100.0 * (rate(o) - rate(u)));
        }
        md += &format!(" {:+.0} | |\n", 100.0 * (o.eval.mean.rate - u.eval.mean.rate));
    }
    md += &format!("\nShared stages (collection, VQ-VAE, encoding): {:.0} CPU minutes.\n", r.shared_cpu_minutes);
    md += &super::results::imagined_futures(&r.tasks, &r.cells);
    md
}
