//! Data-parallel training: every process (rank) of a run holds the whole network, steps
//! on its own batch, and the ranks average their gradients (and BatchNorm running
//! statistics) before each Adam update, so all ranks keep identical weights. One
//! process per GPU, gradients summed by NCCL (`nccl` feature); in-process threads on the
//! CPU for tests ([`Collective::threads`]).
//!
//! Per step each rank contributes one flat f32 buffer: every parameter's gradient,
//! every running statistic, its loss terms and a non-finite flag. The flag makes a NaN
//! on any rank skip the update on all of them (no rank is left waiting in a collective).

use std::path::Path;
use std::sync::{Arc, Barrier, Mutex};

use candle_core::Tensor;

#[cfg(feature = "nccl")]
use crate::ComputeDevice;
use crate::NetError;

fn cand(context: &'static str) -> impl Fn(candle_core::Error) -> NetError {
    move |source| NetError::Candle { context, source: source.into() }
}

/// The group of processes (or threads) of a data-parallel run, seen from one rank.
#[derive(Debug)]
pub struct Collective {
    rank: usize,
    world: usize,
    inner: Inner,
}

#[derive(Debug)]
enum Inner {
    Single,
    Threads(Arc<ThreadGroup>),
    #[cfg(feature = "nccl")]
    Nccl(usize),
}

/// Shared state of an in-process group: one slot per rank and a barrier.
#[derive(Debug)]
struct ThreadGroup {
    slots: Mutex<Vec<Vec<f32>>>,
    barrier: Barrier,
}

impl Collective {
    /// A run of one process (world size 1): nothing to average.
    pub fn single() -> Self {
        Self { rank: 0, world: 1, inner: Inner::Single }
    }

    /// `world` ranks in one process, one per thread, summing on the host in rank order
    /// (deterministic). For tests of the data-parallel logic without GPUs.
    pub fn threads(world: usize) -> Vec<Self> {
        let g = Arc::new(ThreadGroup {
            slots: Mutex::new(vec![Vec::new(); world.max(1)]),
            barrier: Barrier::new(world.max(1)),
        });
        (0..world.max(1))
            .map(|rank| Self { rank, world: world.max(1), inner: Inner::Threads(g.clone()) })
            .collect()
    }

    /// Rank `rank` of `world` processes, one per GPU, joined through NCCL on the
    /// stream of `device` (the network's, so the all-reduce follows its kernels). Rank
    /// 0 creates the group's id and writes it to `id_file` (a fresh path on a file
    /// system every rank sees; written to a temporary name and renamed); the others
    /// wait for it (up to `wait_s` seconds). Public through
    /// `Ffb6dTrainer::nccl_group`.
    pub(crate) fn nccl(
        rank: usize,
        world: usize,
        id_file: &Path,
        device: &candle_core::Device,
        wait_s: f64,
    ) -> Result<Self, NetError> {
        if world == 0 || rank >= world {
            return Err(NetError::Config(format!("rank {rank} of a world of {world}")));
        }
        nccl_impl::join(rank, world, id_file, device, wait_s).map(|slot| Self {
            rank,
            world,
            inner: slot,
        })
    }

    /// True for [`Collective::single`] (no collective at all; a group of one rank
    /// through NCCL still goes through it).
    pub fn is_single(&self) -> bool {
        matches!(self.inner, Inner::Single)
    }

    /// This process's rank (0 writes checkpoints and logs).
    pub fn rank(&self) -> usize {
        self.rank
    }

    /// The number of ranks.
    pub fn world_size(&self) -> usize {
        self.world
    }

    /// The element-wise sum of `t` (1-D f32) over every rank, on `t`'s device.
    pub(crate) fn sum(&self, t: &Tensor) -> Result<Tensor, NetError> {
        match &self.inner {
            Inner::Single => Ok(t.clone()),
            Inner::Threads(g) => {
                let mine = t.to_vec1::<f32>().map_err(cand("reading a gradient buffer"))?;
                let n = mine.len();
                if let Ok(mut s) = g.slots.lock() {
                    s[self.rank] = mine;
                }
                g.barrier.wait();
                let total = g.slots.lock().map(|s| {
                    let mut acc = vec![0f32; n];
                    for slot in s.iter() {
                        for (a, v) in acc.iter_mut().zip(slot) {
                            *a += v;
                        }
                    }
                    (acc, s.iter().all(|x| x.len() == n))
                });
                // nobody overwrites a slot before every rank has read them all
                g.barrier.wait();
                match total {
                    Ok((acc, true)) => {
                        Tensor::from_vec(acc, n, t.device()).map_err(cand("summing buffers"))
                    }
                    Ok((_, false)) => Err(NetError::Batch(
                        "data-parallel ranks sent buffers of different lengths (different \
                         networks?)"
                            .into(),
                    )),
                    Err(_) => Err(NetError::Batch("a data-parallel rank panicked".into())),
                }
            }
            #[cfg(feature = "nccl")]
            Inner::Nccl(slot) => nccl_impl::sum(*slot, t),
        }
    }
}

#[cfg(not(feature = "nccl"))]
mod nccl_impl {
    use super::*;

    pub(super) fn join(
        _rank: usize,
        _world: usize,
        _id_file: &Path,
        _device: &candle_core::Device,
        _wait_s: f64,
    ) -> Result<Inner, NetError> {
        Err(NetError::Device(
            "multi-GPU training needs NCCL: this build has none; rebuild with `--features nccl` \
             (scripts/cuda-toolchain.sh sets up the toolchain)"
                .into(),
        ))
    }
}

#[cfg(feature = "nccl")]
mod nccl_impl {
    //! NCCL through cudarc (re-exported by candle). A communicator is tied to the thread
    //! that made it (it holds a raw handle): it lives in a thread-local table and the
    //! all-reduce op names its slot, so no handle crosses threads.
    use std::cell::RefCell;
    use std::time::{Duration, Instant};

    use candle_core::backend::BackendStorage;
    use candle_core::cuda_backend::cudarc::nccl::{Comm, Id, ReduceOp};
    use candle_core::{CpuStorage, CudaStorage, CustomOp1, Layout, Shape};

    use super::*;

    thread_local! {
        static COMMS: RefCell<Vec<Comm>> = const { RefCell::new(Vec::new()) };
    }

    fn hex(id: &Id) -> String {
        id.internal().iter().map(|&c| format!("{:02x}", c as u8)).collect()
    }

    fn unhex(s: &str) -> Option<Id> {
        let s = s.trim();
        if s.len() != 256 {
            return None;
        }
        let mut internal = [0 as std::ffi::c_char; 128];
        for (i, b) in internal.iter_mut().enumerate() {
            *b = u8::from_str_radix(s.get(2 * i..2 * i + 2)?, 16).ok()? as std::ffi::c_char;
        }
        Some(Id::uninit(internal))
    }

    pub(super) fn join(
        rank: usize,
        world: usize,
        id_file: &Path,
        device: &candle_core::Device,
        wait_s: f64,
    ) -> Result<Inner, NetError> {
        let io = |source| NetError::Io { path: id_file.to_path_buf(), source };
        let nccl = |e: candle_core::cuda_backend::cudarc::nccl::result::NcclError| {
            NetError::Device(format!("NCCL (rank {rank} of {world}): {e:?}"))
        };
        let id = if rank == 0 {
            let id = Id::new().map_err(nccl)?;
            let tmp = id_file.with_extension("tmp");
            std::fs::write(&tmp, hex(&id)).map_err(io)?;
            std::fs::rename(&tmp, id_file).map_err(io)?;
            id
        } else {
            let t0 = Instant::now();
            loop {
                if let Ok(s) = std::fs::read_to_string(id_file) {
                    break unhex(&s).ok_or_else(|| NetError::Checkpoint {
                        path: id_file.to_path_buf(),
                        reason: "not an NCCL id (256 hex digits)".into(),
                    })?;
                }
                if t0.elapsed().as_secs_f64() > wait_s {
                    return Err(NetError::Device(format!(
                        "rank {rank}: no NCCL id from rank 0 in {}, after {wait_s} s",
                        id_file.display()
                    )));
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        };
        let stream = match device {
            candle_core::Device::Cuda(d) => d.cuda_stream(),
            _ => {
                return Err(NetError::Device(format!(
                    "NCCL needs the network on a CUDA device, not {}",
                    ComputeDevice::of(device)
                )))
            }
        };
        let comm = Comm::from_rank(stream, rank, world, id).map_err(nccl)?;
        let slot = COMMS.with(|c| {
            let mut c = c.borrow_mut();
            c.push(comm);
            c.len() - 1
        });
        Ok(Inner::Nccl(slot))
    }

    struct Sum(usize);

    impl CustomOp1 for Sum {
        fn name(&self) -> &'static str {
            "nccl-all-reduce-sum"
        }

        fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
            candle_core::bail!("NCCL all-reduce: the buffer is on the CPU, not a CUDA device")
        }

        fn cuda_fwd(
            &self,
            s: &CudaStorage,
            l: &Layout,
        ) -> candle_core::Result<(CudaStorage, Shape)> {
            let Some((a, b)) = l.contiguous_offsets() else {
                candle_core::bail!("NCCL all-reduce: non-contiguous buffer")
            };
            let src = s.as_cuda_slice::<f32>()?.slice(a..b);
            let dev = s.device().clone();
            let mut dst = dev.alloc_zeros::<f32>(b - a)?;
            COMMS.with(|c| -> candle_core::Result<()> {
                let c = c.borrow();
                let Some(comm) = c.get(self.0) else {
                    candle_core::bail!("NCCL all-reduce: no communicator on this thread")
                };
                comm.all_reduce(&src, &mut dst, &ReduceOp::Sum)
                    .map_err(|e| candle_core::Error::Msg(format!("NCCL all-reduce: {e:?}")))?;
                Ok(())
            })?;
            Ok((CudaStorage::wrap_cuda_slice(dst, dev), l.shape().clone()))
        }
    }

    pub(super) fn sum(slot: usize, t: &Tensor) -> Result<Tensor, NetError> {
        t.contiguous()
            .and_then(|t| t.apply_op1_no_bwd(&Sum(slot)))
            .map_err(cand("the NCCL all-reduce of the gradients"))
    }
}
