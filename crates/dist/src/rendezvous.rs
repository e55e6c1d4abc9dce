//! How the ranks agree on an NCCL communicator: rank 0 makes its unique id
//! and hands it, over TCP at `MASTER_ADDR` and the rendezvous port, to every
//! other rank. Each rank introduces itself with its rank and the world size
//! it was launched into, so that ranks of two different launches are told
//! apart rather than joined.

use anyhow::{bail, Context, Result};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

const MAGIC: &[u8; 8] = b"vpdd-dp1";

/// Rank 0 passes `payload` (and gets it back); every other rank passes
/// `None` and receives rank 0's. Fails after `timeout` when a rank is missing.
pub fn exchange(rank: usize, world: usize, addr: &str, port: u16, payload: Option<&[u8]>, timeout: Duration) -> Result<Vec<u8>> {
    let deadline = Instant::now() + timeout;
    match (rank, payload) {
        (0, Some(p)) => serve(world, port, p, deadline),
        (0, None) => bail!("rank 0 must give the payload"),
        (_, Some(_)) => bail!("only rank 0 gives the payload"),
        (r, None) => fetch(r, world, addr, port, deadline),
    }
}

fn serve(world: usize, port: u16, payload: &[u8], deadline: Instant) -> Result<Vec<u8>> {
    let listener =
        TcpListener::bind(("0.0.0.0", port)).with_context(|| format!("rank 0 cannot listen on port {port} for the other ranks"))?;
    listener.set_nonblocking(true)?;
    let mut joined = vec![false; world];
    joined[0] = true;
    while joined.iter().any(|j| !j) {
        match listener.accept() {
            Ok((mut s, peer)) => {
                s.set_nonblocking(false)?;
                s.set_read_timeout(Some(Duration::from_secs(10)))?;
                let mut hello = [0u8; 16];
                s.read_exact(&mut hello).with_context(|| format!("{peer}: no greeting"))?;
                let (rank, their_world) =
                    (u32::from_le_bytes(hello[8..12].try_into()?) as usize, u32::from_le_bytes(hello[12..].try_into()?) as usize);
                if &hello[..8] != MAGIC {
                    continue; // not one of ours (a port scan, another program): ignore it
                }
                if their_world != world {
                    bail!("{peer} is rank {rank} of a world of {their_world}; this launch has {world} ranks");
                }
                if rank == 0 || rank >= world || joined[rank] {
                    bail!("{peer} claims rank {rank}, which is {}", if rank >= world { "outside the world" } else { "taken" });
                }
                s.write_all(&(payload.len() as u32).to_le_bytes())?;
                s.write_all(payload)?;
                joined[rank] = true;
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if Instant::now() > deadline {
                    let missing: Vec<usize> = (0..world).filter(|&r| !joined[r]).collect();
                    bail!("ranks {missing:?} did not reach rank 0 on port {port} in time");
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => return Err(e).context("accepting a rank"),
        }
    }
    Ok(payload.to_vec())
}

fn fetch(rank: usize, world: usize, addr: &str, port: u16, deadline: Instant) -> Result<Vec<u8>> {
    let target =
        (addr, port).to_socket_addrs().with_context(|| format!("MASTER_ADDR {addr}: no such host"))?.next().context("no address")?;
    // Rank 0 may not be listening yet: try until the deadline.
    let mut s = loop {
        match TcpStream::connect_timeout(&target, Duration::from_secs(1)) {
            Ok(s) => break s,
            Err(e) if Instant::now() > deadline => {
                return Err(e).with_context(|| format!("rank {rank} could not reach rank 0 at {target}"))
            }
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    s.set_read_timeout(Some(deadline.saturating_duration_since(Instant::now()).max(Duration::from_secs(1))))?;
    let mut hello = MAGIC.to_vec();
    hello.extend((rank as u32).to_le_bytes());
    hello.extend((world as u32).to_le_bytes());
    s.write_all(&hello)?;
    let mut len = [0u8; 4];
    s.read_exact(&mut len).with_context(|| format!("rank 0 at {target} closed the connection (see its error)"))?;
    let mut payload = vec![0u8; u32::from_le_bytes(len) as usize];
    s.read_exact(&mut payload)?;
    Ok(payload)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn free_port() -> u16 {
        TcpListener::bind(("127.0.0.1", 0)).unwrap().local_addr().unwrap().port()
    }

    #[test]
    fn every_rank_receives_rank_0s_payload() {
        let (port, world) = (free_port(), 4);
        let id: Vec<u8> = (0..128u8).collect();
        let handles: Vec<_> = (0..world)
            .map(|r| {
                let id = id.clone();
                std::thread::spawn(move || {
                    exchange(r, world, "127.0.0.1", port, (r == 0).then_some(&id[..]), Duration::from_secs(20)).unwrap()
                })
            })
            .collect();
        for h in handles {
            assert_eq!(h.join().unwrap(), id);
        }
    }

    #[test]
    fn a_missing_rank_or_a_rank_of_another_launch_is_an_error() {
        let port = free_port();
        let e = exchange(1, 2, "127.0.0.1", port, None, Duration::from_millis(300)).unwrap_err();
        assert!(format!("{e:#}").contains("could not reach rank 0"), "{e:#}");
        let e = exchange(0, 2, "127.0.0.1", port, Some(b"x"), Duration::from_millis(300)).unwrap_err().to_string();
        assert!(e.contains("ranks [1] did not reach rank 0"), "{e}");
        let port = free_port();
        let root = std::thread::spawn(move || exchange(0, 3, "127.0.0.1", port, Some(b"x"), Duration::from_secs(20)));
        let stranger = exchange(1, 2, "127.0.0.1", port, None, Duration::from_secs(20));
        let e = root.join().unwrap().unwrap_err().to_string();
        assert!(e.contains("of a world of 2; this launch has 3 ranks"), "{e}");
        assert!(stranger.is_err());
    }
}
