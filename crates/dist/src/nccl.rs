//! [`Collective`] over NCCL, one process per GPU. NCCL and the CUDA driver
//! are loaded when a communicator is first made (cudarc's run-time loading),
//! so a CPU build links neither. The torch wheel ships `libnccl.so.2`;
//! cudarc asks for `libnccl.so`, which `scripts/setup.sh` links beside it
//! and the build script puts on the binaries' run path.
//!
//! Operations run on the CUDA default stream, the one torch's kernels use
//! unless a program picks another (vpdd does not), so they are ordered after
//! the backward pass that wrote the gradients and before the optimiser step
//! that reads them, without a host synchronisation.

use crate::launch::Launch;
use crate::Collective;
use anyhow::{bail, Context, Result};
use cudarc::nccl::{result, sys};
use std::time::Duration;
use tch::{Device, Kind, Tensor};

pub struct Nccl {
    comm: sys::ncclComm_t,
    rank: usize,
    world: usize,
    pub device: Device,
    local_rank: usize,
}

/// How long rank 0 waits for the other ranks to ask for the NCCL id.
const RENDEZVOUS_TIMEOUT: Duration = Duration::from_secs(300);

fn nccl_error(e: result::NcclError) -> anyhow::Error {
    // SAFETY: ncclGetErrorString returns a static string for any result code.
    let text = unsafe { std::ffi::CStr::from_ptr(sys::ncclGetErrorString(e.0)) };
    anyhow::anyhow!("NCCL: {}", text.to_string_lossy())
}

impl Nccl {
    /// Joins the world of `launch` on GPU `LOCAL_RANK`: rank 0 makes the
    /// NCCL id and hands it to the others ([`crate::rendezvous`]).
    pub fn connect(launch: &Launch) -> Result<Self> {
        let world_msg = format!("WORLD_SIZE={} asks for data-parallel training over NCCL", launch.world);
        if !tch::Cuda::is_available() {
            bail!("{world_msg}, but torch sees no CUDA device here; unset WORLD_SIZE to train in one process");
        }
        let gpus = tch::Cuda::device_count() as usize;
        if launch.local_rank >= gpus {
            bail!("LOCAL_RANK={} but this machine has {gpus} GPU(s)", launch.local_rank);
        }
        // SAFETY: only asks the loader whether the library opens.
        if !unsafe { sys::is_culib_present() } {
            bail!("{world_msg}, but libnccl.so is not on the library path; run scripts/setup.sh (it links the torch wheel's libnccl.so.2 as libnccl.so), or add a folder holding libnccl.so to LD_LIBRARY_PATH");
        }
        // NCCL binds the communicator to the calling thread's current device.
        cudarc::driver::result::init().map_err(|e| anyhow::anyhow!("CUDA driver: {e:?}"))?;
        let dev = cudarc::driver::result::device::get(launch.local_rank as i32)
            .map_err(|e| anyhow::anyhow!("CUDA device {}: {e:?}", launch.local_rank))?;
        // SAFETY: the primary context of a valid device, made current on this thread.
        unsafe {
            let ctx = cudarc::driver::result::primary_ctx::retain(dev).map_err(|e| anyhow::anyhow!("CUDA context: {e:?}"))?;
            cudarc::driver::result::ctx::set_current(ctx).map_err(|e| anyhow::anyhow!("CUDA context: {e:?}"))?;
        }
        let id = if launch.rank == 0 { Some(result::get_uniqueid().map_err(nccl_error)?) } else { None };
        let bytes: Option<Vec<u8>> = id.map(|id| id.internal.iter().map(|&c| c as u8).collect());
        let shared = crate::rendezvous::exchange(
            launch.rank,
            launch.world,
            &launch.master_addr,
            launch.rendezvous_port,
            bytes.as_deref(),
            RENDEZVOUS_TIMEOUT,
        )
        .context("the NCCL rendezvous")?;
        let mut id = sys::ncclUniqueId { internal: [0; 128] };
        if shared.len() != id.internal.len() {
            bail!("rank 0 sent an NCCL id of {} bytes, not {}", shared.len(), id.internal.len());
        }
        for (d, s) in id.internal.iter_mut().zip(&shared) {
            *d = *s as std::ffi::c_char;
        }
        let mut comm = std::ptr::null_mut();
        // SAFETY: comm is written by NCCL; the id is the one rank 0 made.
        unsafe { result::comm_init_rank(&mut comm, launch.world as i32, id, launch.rank as i32) }.map_err(nccl_error)?;
        Ok(Self { comm, rank: launch.rank, world: launch.world, device: Device::Cuda(launch.local_rank), local_rank: launch.local_rank })
    }

    fn buffer(&self, t: &Tensor) -> Result<(*mut std::ffi::c_void, usize, sys::ncclDataType_t)> {
        if t.device() != self.device {
            bail!("an NCCL buffer must be on {:?}, not {:?}", self.device, t.device());
        }
        if !t.is_contiguous() {
            bail!("an NCCL buffer must be contiguous");
        }
        let kind = match t.kind() {
            Kind::Float => sys::ncclDataType_t::ncclFloat32,
            Kind::Double => sys::ncclDataType_t::ncclFloat64,
            Kind::BFloat16 => sys::ncclDataType_t::ncclBfloat16,
            k => bail!("NCCL buffers here are f32, f64 or bf16, not {k:?}"),
        };
        Ok((t.data_ptr(), t.numel(), kind))
    }
}

impl Collective for Nccl {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world(&self) -> usize {
        self.world
    }
    fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()> {
        let (ptr, n, kind) = self.buffer(t)?;
        // SAFETY: an in-place reduction over a live, contiguous device buffer of n elements.
        unsafe { result::all_reduce(ptr, ptr, n, kind, sys::ncclRedOp_t::ncclSum, self.comm, std::ptr::null_mut()) }.map_err(nccl_error)?;
        Ok(())
    }
    fn broadcast(&self, t: &mut Tensor, root: usize) -> Result<()> {
        let (ptr, n, kind) = self.buffer(t)?;
        // SAFETY: as above.
        unsafe { result::broadcast(ptr, ptr, n, kind, root as i32, self.comm, std::ptr::null_mut()) }.map_err(nccl_error)?;
        Ok(())
    }
    fn barrier(&self) -> Result<()> {
        let mut one = Tensor::ones([1], (Kind::Float, self.device));
        self.all_reduce_sum(&mut one)?;
        tch::Cuda::synchronize(self.local_rank as i64);
        Ok(())
    }
}

impl Drop for Nccl {
    fn drop(&mut self) {
        // SAFETY: the communicator made in connect, destroyed once.
        let _ = unsafe { result::comm_destroy(self.comm) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The torch wheel's NCCL opens by the name cudarc asks for (the link
    /// scripts/setup.sh makes, on the run path the build script sets) and
    /// makes a communicator id, which needs no GPU.
    #[test]
    fn the_wheels_nccl_loads_at_run_time() {
        assert!(unsafe { sys::is_culib_present() }, "libnccl.so is not found; scripts/setup.sh links it");
        let v = result::get_nccl_version().map_err(nccl_error).unwrap();
        assert!(v >= 22900, "NCCL {v}; the bindings are of 2.29");
        let id = result::get_uniqueid().map_err(nccl_error).unwrap();
        assert!(id.internal.iter().any(|&c| c != 0), "an empty id");
    }

    /// Where no GPU is, asking for NCCL is a clear error, not a panic in the loader.
    #[test]
    fn without_a_gpu_nccl_is_refused_with_the_reason() {
        if tch::Cuda::is_available() {
            return; // this check is for CPU machines; a GPU machine runs the real path (BENCHMARKS.md)
        }
        let l = Launch { rank: 0, world: 2, local_rank: 0, master_addr: "127.0.0.1".into(), rendezvous_port: 1 };
        let e = Nccl::connect(&l).err().expect("refused").to_string();
        assert!(e.contains("WORLD_SIZE=2") && e.contains("no CUDA device"), "{e}");
    }
}
