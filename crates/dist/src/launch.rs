//! Where a data-parallel process stands, read from the environment
//! variables the field launches ranks with (`torchrun` sets all of them):
//! `RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`, `MASTER_PORT`.

use anyhow::{bail, Context, Result};

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Launch {
    pub rank: usize,
    pub world: usize,
    /// The GPU of this process on its machine.
    pub local_rank: usize,
    pub master_addr: String,
    /// Where rank 0 hands the NCCL id to the others ([`Self::rendezvous_port`]).
    pub rendezvous_port: u16,
}

impl Launch {
    /// The launch of this process; `None` when no world of more than one
    /// rank is named (`WORLD_SIZE` unset or 1): training runs alone.
    pub fn from_env() -> Result<Option<Self>> {
        Self::from_vars(|k| std::env::var(k).ok())
    }

    /// [`Self::from_env`] over any lookup of the variables.
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Option<Self>> {
        let number = |k: &str| -> Result<Option<usize>> {
            var(k).map(|v| v.trim().parse::<usize>().with_context(|| format!("{k}={v:?} is not a whole number"))).transpose()
        };
        let world = match number("WORLD_SIZE")? {
            None | Some(1) => return Ok(None),
            Some(0) => bail!("WORLD_SIZE=0: a world needs at least one rank"),
            Some(w) => w,
        };
        let need = |k: &str| -> Result<usize> {
            number(k)?.with_context(|| format!("WORLD_SIZE={world} but {k} is not set; launch with torchrun, or set RANK, LOCAL_RANK, MASTER_ADDR and MASTER_PORT for every rank"))
        };
        let (rank, local_rank) = (need("RANK")?, need("LOCAL_RANK")?);
        if rank >= world {
            bail!("RANK={rank} is outside the world of WORLD_SIZE={world} ranks (0..{})", world - 1);
        }
        let master_addr = var("MASTER_ADDR").filter(|a| !a.is_empty()).context("WORLD_SIZE > 1 but MASTER_ADDR is not set")?;
        let master_port = need("MASTER_PORT")?;
        let port = |p: usize, what: &str| u16::try_from(p).ok().filter(|&p| p > 0).with_context(|| format!("{what}={p} is not a TCP port"));
        let rendezvous_port = match number("VPDD_RENDEZVOUS_PORT")? {
            Some(p) => port(p, "VPDD_RENDEZVOUS_PORT")?,
            // torchrun's agent may already serve its own store on MASTER_PORT
            // (it says so in TORCHELASTIC_USE_AGENT_STORE); the next port is ours then.
            None if var("TORCHELASTIC_USE_AGENT_STORE").is_some_and(|v| v.eq_ignore_ascii_case("true")) => {
                port(master_port + 1, "MASTER_PORT + 1")?
            }
            None => port(master_port, "MASTER_PORT")?,
        };
        Ok(Some(Self { rank, world, local_rank, master_addr, rendezvous_port }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn launch(vars: &[(&str, &str)]) -> Result<Option<Launch>> {
        let m: HashMap<String, String> = vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        Launch::from_vars(|k| m.get(k).cloned())
    }

    #[test]
    fn reads_torchruns_variables_and_refuses_incomplete_or_wrong_ones() {
        assert_eq!(launch(&[]).unwrap(), None);
        assert_eq!(launch(&[("WORLD_SIZE", "1"), ("RANK", "0")]).unwrap(), None);
        let full = [("WORLD_SIZE", "4"), ("RANK", "2"), ("LOCAL_RANK", "0"), ("MASTER_ADDR", "10.0.0.1"), ("MASTER_PORT", "29500")];
        let l = launch(&full).unwrap().unwrap();
        assert_eq!(l, Launch { rank: 2, world: 4, local_rank: 0, master_addr: "10.0.0.1".into(), rendezvous_port: 29500 });
        let mut agent = full.to_vec();
        agent.push(("TORCHELASTIC_USE_AGENT_STORE", "True"));
        assert_eq!(launch(&agent).unwrap().unwrap().rendezvous_port, 29501, "torchrun's agent holds MASTER_PORT");
        agent.push(("VPDD_RENDEZVOUS_PORT", "31000"));
        assert_eq!(launch(&agent).unwrap().unwrap().rendezvous_port, 31000);
        let err = |vars: Vec<(&str, &str)>| launch(&vars).unwrap_err().to_string();
        let without = |k: &str| full.iter().copied().filter(|(n, _)| *n != k).collect::<Vec<_>>();
        assert!(err(without("RANK")).contains("RANK is not set"));
        assert!(err(without("MASTER_ADDR")).contains("MASTER_ADDR is not set"));
        let with =
            |k: &'static str, v: &'static str| full.iter().copied().map(|(n, x)| if n == k { (n, v) } else { (n, x) }).collect::<Vec<_>>();
        assert!(err(with("RANK", "4")).contains("outside the world"));
        assert!(err(with("WORLD_SIZE", "four")).contains("not a whole number"));
        assert!(err(with("MASTER_PORT", "70000")).contains("not a TCP port"));
    }
}
