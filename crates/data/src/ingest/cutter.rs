//! Frames to clips: static clips dropped, runs of kept clips grouped into
//! episodes (the module doc of [`super`]).

/// Cuts a stream of frames into clips, drops static ones and groups runs of
/// kept clips into episodes (see the module doc).
pub struct ClipCutter {
    frame_bytes: usize,
    clip_frames: usize,
    stride: usize,
    threshold: f32,
    max_clips: usize,
    /// Frames before this one are skipped (resuming a video); a multiple of `stride`.
    first_frame: usize,
    next_frame: usize,
    clip: Vec<u8>,
    /// The open episode: its first frame's index, its frames, its clips.
    open: Option<(usize, Vec<u8>, usize)>,
    /// Frames after the open episode's last clip, kept only if the next clip is.
    gap: Vec<u8>,
    pub kept: u64,
    pub dropped: u64,
}

impl ClipCutter {
    pub fn new(frame_bytes: usize, clip_frames: usize, stride: usize, threshold: f32, max_clips: usize, first_frame: usize) -> Self {
        assert!(clip_frames >= 2 && stride >= clip_frames && max_clips >= 1, "clips of {clip_frames} frames every {stride}");
        Self {
            frame_bytes,
            clip_frames,
            stride,
            threshold,
            max_clips,
            first_frame: first_frame.div_ceil(stride) * stride,
            next_frame: 0,
            clip: Vec::with_capacity(clip_frames * frame_bytes),
            open: None,
            gap: Vec::new(),
            kept: 0,
            dropped: 0,
        }
    }

    /// Takes the next frame of the video; returns an episode `(first frame, frames)` when one ends.
    pub fn push(&mut self, frame: &[u8]) -> Option<(usize, Vec<u8>)> {
        debug_assert_eq!(frame.len(), self.frame_bytes);
        let index = self.next_frame;
        self.next_frame += 1;
        if index < self.first_frame {
            return None;
        }
        let phase = index % self.stride;
        if phase >= self.clip_frames {
            if self.open.is_some() {
                self.gap.extend_from_slice(frame);
            }
            return None;
        }
        self.clip.extend_from_slice(frame);
        if phase + 1 < self.clip_frames {
            return None;
        }
        let start = index + 1 - self.clip_frames;
        if clip_motion(&self.clip, self.frame_bytes) < self.threshold {
            self.dropped += 1;
            self.clip.clear();
            return self.close();
        }
        self.kept += 1;
        let (_, frames, clips) = self.open.get_or_insert_with(|| (start, Vec::new(), 0));
        frames.append(&mut self.gap);
        frames.append(&mut self.clip);
        *clips += 1;
        if *clips >= self.max_clips {
            self.close()
        } else {
            None
        }
    }

    /// The episode still open at the end of the video.
    pub fn finish(mut self) -> Option<(usize, Vec<u8>)> {
        self.close()
    }

    fn close(&mut self) -> Option<(usize, Vec<u8>)> {
        self.gap.clear();
        self.open.take().map(|(start, frames, _)| (start, frames))
    }
}

/// Mean absolute difference between consecutive frames of a clip, in
/// intensity levels (0–255), over every pixel and channel.
pub fn clip_motion(clip: &[u8], frame_bytes: usize) -> f32 {
    let frames: Vec<&[u8]> = clip.chunks_exact(frame_bytes).collect();
    let pairs = frames.len().saturating_sub(1);
    if pairs == 0 {
        return 0.0;
    }
    let total: u64 = frames.windows(2).map(|w| w[0].iter().zip(w[1]).map(|(&a, &b)| a.abs_diff(b) as u64).sum::<u64>()).sum();
    total as f32 / (pairs * frame_bytes) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frame `f` of a 1-pixel "video" has value `values[f]`.
    fn cut(values: &[u8], max_clips: usize, first_frame: usize) -> (Vec<(usize, Vec<u8>)>, u64, u64) {
        let mut c = ClipCutter::new(3, 4, 8, 0.5, max_clips, first_frame);
        let mut out: Vec<_> = values.iter().filter_map(|&v| c.push(&[v; 3])).collect();
        let (kept, dropped) = (c.kept, c.dropped);
        out.extend(c.finish());
        let out = out.into_iter().map(|(s, f)| (s, f.chunks(3).map(|p| p[0]).collect())).collect();
        (out, kept, dropped)
    }

    #[test]
    fn kept_clips_join_with_the_frames_between_them_and_static_ones_split_episodes() {
        // 40 frames: moving, except frames 16..24 (the third clip is static)
        let values: Vec<u8> = (0..40).map(|f| if (16..24).contains(&f) { 100 } else { f as u8 }).collect();
        let (eps, kept, dropped) = cut(&values, 64, 0);
        assert_eq!((kept, dropped), (4, 1));
        assert_eq!(eps.len(), 2);
        assert_eq!(eps[0], (0, (0..12).collect::<Vec<u8>>()), "clips at 0 and 8 with the frames between");
        assert_eq!(eps[1], (24, (24..36).collect::<Vec<u8>>()), "clips at 24 and 32; the tail after the last clip is not kept");
    }

    #[test]
    fn long_runs_are_capped_and_resuming_starts_at_the_next_clip() {
        let values: Vec<u8> = (0..40).map(|f| f as u8).collect();
        let (eps, ..) = cut(&values, 2, 0);
        assert_eq!(eps.iter().map(|e| (e.0, e.1.len())).collect::<Vec<_>>(), vec![(0, 12), (16, 12), (32, 4)]);
        let (eps, ..) = cut(&values, 64, 12);
        assert_eq!(eps[0].0, 16);
        assert_eq!(eps[0].1.len(), 20);
    }

    #[test]
    fn motion_is_the_mean_absolute_frame_difference() {
        let clip: Vec<u8> = [10u8, 10, 14, 14, 10, 10].to_vec(); // 3 frames of 2 bytes
        assert_eq!(clip_motion(&clip, 2), 4.0);
        assert_eq!(clip_motion(&[5, 5], 2), 0.0);
    }
}
