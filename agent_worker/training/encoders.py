"""Training stages of the high-level manager's perception: matcher calibration and clusters, the SMoG and
contrastive encoders, features with the isomap and its imitator, the Figure-5 evaluation, memory proxy maps."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from agent_worker.training.clusters import (
    ALPHA_C,
    CLUSTER_MAX_YAW_DEG,
    CLUSTER_RADIUS_M,
    CLUSTER_SHORTLIST,
    build_clusters,
    thumbnail_descriptor,
)
from agent_worker.perception.isomap import isomap_embed, train_imitator
from agent_worker.perception.matching import Calibration, Matcher, fit_calibration, sample_calibration_pairs
from agent_worker.perception.mpm import MemoryProxyMap
from agent_worker.nn.smog import Contrastive, SMoG, SMoGConfig
from agent_worker.training.base import TrainerBase, log, optimizer_step, resume_epoch, save_epoch


class EncoderStages(TrainerBase):
    # ---- clusters ---------------------------------------------------------------------------------------
    def stage_clusters(self) -> None:
        d = self._data()
        matcher = Matcher(max_side=self.p.match_side)
        train = np.flatnonzero(~d.is_val)
        feats, thumbs = [], []
        for k in tqdm(train, desc="keypoints", disable=not self.progress, leave=False):
            rgb = d.frame(int(k)).load_rgb()
            feats.append(matcher.features(rgb))
            thumbs.append(thumbnail_descriptor(rgb))
        locs = np.asarray([d.frame(int(k)).location for k in train])
        yaws = np.asarray([d.frame(int(k)).yaw for k in train])
        traj_ids = [d.cache.refs[int(k)].traj for k in train]
        # one sample of matched pairs, two fits: the 1 m / 45 deg confidence of goal matching and stopping
        # (alpha_k, alpha_m), and the looser one whose alpha_c gives clusters of the paper's size
        cal, cluster_cal, table, cluster_table = Calibration(), Calibration(), [], []
        try:
            pairs = sample_calibration_pairs(feats, locs, yaws, traj_ids, matcher, n_pairs=self.p.calib_pairs,
                                             seed=self.seed)
            rep = fit_calibration(pairs)
            crep = fit_calibration(pairs, radius_m=CLUSTER_RADIUS_M, max_yaw_deg=CLUSTER_MAX_YAW_DEG)
            cal, table, cluster_cal, cluster_table = rep.calibration, rep.table, crep.calibration, crep.table
        except ValueError as err:  # too little data to fit: keep the documented defaults
            log.warning("matcher calibration skipped: %s", err)
        cal.save(self.work / "matcher_calibration.json")
        cluster_cal.save(self.work / "cluster_calibration.json")
        cmatcher = Matcher(cluster_cal, max_side=self.p.match_side)
        with tqdm(total=len(train), desc="clusters", disable=not self.progress, leave=False) as bar:
            res = build_clusters(feats, [d.env(int(k)) for k in train], [d.traj_name(int(k)) for k in train],
                                 cmatcher, alpha_c=ALPHA_C, descriptors=np.stack(thumbs),
                                 shortlist=CLUSTER_SHORTLIST, progress=bar.update)
        np.save(self.work / "clusters.npy", res.labels)
        self.state.metrics["matcher"] = {"calibration": asdict(cal), "distance_table": table,
                                         "cluster_calibration": asdict(cluster_cal),
                                         "cluster_distance_table": cluster_table}
        sizes = np.bincount(res.labels)
        self.state.metrics["clusters"] = {**res.summary(), "per_trajectory": res.per_trajectory,
                                          "alpha_c": ALPHA_C, "shortlist": CLUSTER_SHORTLIST,
                                          "frames_in_multi_member_clusters": float((sizes[res.labels] >= 2).mean())}

    # ---- encoders ---------------------------------------------------------------------------------------
    def _pairs(self, labels: np.ndarray, rng: np.random.Generator, batch: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """An epoch of batches: each batch takes two different frames from each of ``batch`` distinct clusters."""
        members = [np.flatnonzero(labels == c) for c in range(int(labels.max()) + 1)]
        multi = [m for m in members if len(m) >= 2]
        pool = multi if len(multi) >= 2 else [m for m in members if len(m)]
        n_batches = max(1, len(labels) // (2 * batch))
        out = []
        for _ in range(n_batches):
            cs = rng.choice(len(pool), size=min(batch, len(pool)), replace=False)
            a, b = [], []
            for c in cs:
                m = pool[c]
                i, j = rng.choice(len(m), size=2, replace=len(m) < 2)
                a.append(m[i])
                b.append(m[j])
            out.append((np.asarray(a), np.asarray(b)))
        return out

    def stage_encoder(self, kind: str) -> None:
        labels = np.load(self.work / "clusters.npy")
        enc = self._new_encoder()
        model: SMoG | Contrastive
        if kind == "smog":
            model = SMoG(enc, SMoGConfig(n_groups=min(self.p.n_groups, max(2, int(labels.max()) + 1)),
                                         instance_epochs=1, reset_every=5))
            epochs = self.p.smog_epochs
        else:
            model = Contrastive(enc)
            epochs = self.p.contrastive_epochs
        opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=self.p.lr)
        ck = self.work / f"{kind}.ckpt"
        s = resume_epoch(ck, model, opt)
        start, losses = s["epoch"], s.get("losses", [])
        if kind == "smog" and "groups_ready" in s:
            model.groups_ready = s["groups_ready"]  # type: ignore[union-attr]
        rng = np.random.default_rng(self.seed + 17)
        for _ in range(start):  # replay the sampler so a resumed run sees the same batches
            self._pairs(labels, rng, self.p.smog_batch)
        model.train()
        for epoch in range(start, epochs):
            self._check_time()
            if isinstance(model, SMoG) and epoch >= model.config.instance_epochs and (
                not model.groups_ready or (epoch - model.config.instance_epochs) % model.config.reset_every == 0
            ):
                model.reset_groups(self.seed + epoch)
            group_phase = isinstance(model, SMoG) and epoch >= model.config.instance_epochs
            total, n = 0.0, 0
            batches = self._pairs(labels, rng, self.p.smog_batch)
            for a, b in tqdm(batches, desc=f"{kind} {epoch + 1}/{epochs}", disable=not self.progress, leave=False):
                loss = model.loss(self._images(a), self._images(b), group_phase)
                total += optimizer_step(loss, opt)
                model.momentum_update()
                n += 1
            losses.append(total / max(n, 1))
            save_epoch(ck, model, opt, None, epoch + 1, losses=losses, groups_ready=getattr(model, "groups_ready", False))
        torch.save(enc.state_dict(), self.work / f"{kind}_encoder.pt")
        self.state.metrics.setdefault("losses", {})[kind] = losses

    # ---- features, isomap, imitator, figure 5 ----------------------------------------------------------
    def stage_features(self) -> None:
        d = self._data()
        feats = {"smog": self._encode(self._encoder("smog"))}
        np.save(self.work / "features.npy", feats["smog"])
        train = np.flatnonzero(~d.is_val)
        iso = isomap_embed(feats["smog"][train], max_fit=self.p.isomap_max_fit, seed=self.seed)
        imitator, im_losses = train_imitator(feats["smog"][train], iso.embedding, epochs=self.p.imitator_epochs,
                                             seed=self.seed)
        torch.save(imitator.state_dict(), self.work / "imitator.pt")
        with torch.no_grad():
            pos = imitator(torch.from_numpy(feats["smog"])).numpy()
        np.save(self.work / "latent2d.npy", pos)
        np.save(self.work / "isomap_train.npy", iso.embedding)
        self.state.metrics.setdefault("losses", {})["imitator"] = im_losses

    def stage_figure5(self) -> None:
        d = self._data()
        pool = np.flatnonzero(d.is_val) if d.is_val.any() else np.arange(len(d.cache))
        feats = {kind: self._encode(self._encoder(kind), pool) for kind in ("smog", "contrastive", "untrained")}
        self.state.metrics["figure5"] = self._figure5(pool, feats)

    def _figure5(self, pool: np.ndarray, feats: dict[str, np.ndarray]) -> dict[str, Any]:
        """Latent distance vs true distance between views of the same trajectory (held-out envs if any).

        ``feats[kind][k]`` is the feature of frame ``pool[k]``. True distance: the geodesic between the two views
        where the demonstrations carry one (sim_worker/demos/geodesics.py), else the Euclidean distance."""
        from scipy.stats import pearsonr, spearmanr

        d = self._data()
        trajs = np.asarray([d.cache.refs[k].traj for k in pool])
        rng = np.random.default_rng(self.seed + 5)
        pa, pb = [], []
        for _ in range(self.p.figure5_pairs * 3):
            i, j = rng.choice(len(pool), size=2, replace=False)
            if trajs[i] == trajs[j]:
                pa.append(pool[i])
                pb.append(pool[j])
            if len(pa) >= self.p.figure5_pairs:
                break
        if len(pa) < 3:
            return {"pairs": 0}
        a, b = np.asarray(pa), np.asarray(pb)
        locs = np.asarray([d.frame(k).location for k in range(len(d.cache))])
        euclid = np.linalg.norm(locs[a] - locs[b], axis=1)
        geo = [d.trajectories[d.cache.refs[i].traj].geodesic(d.cache.refs[i].frame, d.cache.refs[j].frame)
               for i, j in zip(a, b)]
        has_geo = np.asarray([g is not None and np.isfinite(g) for g in geo])
        geodesic = bool(has_geo.all())
        if geodesic:
            true = np.asarray(geo, dtype=np.float64)
        else:
            true = euclid
        row = {int(k): r for r, k in enumerate(pool)}
        ia, ib = np.asarray([row[int(k)] for k in a]), np.asarray([row[int(k)] for k in b])
        out: dict[str, Any] = {"pairs": len(a), "source": "val" if d.is_val.any() else "train",
                               "distance": "geodesic" if geodesic else "euclidean",
                               "geodesic_coverage": float(has_geo.mean()),
                               "true_dist": true.tolist(), "models": {}}
        for kind, f in feats.items():
            lat = np.linalg.norm(f[ia] - f[ib], axis=1)
            out["models"][kind] = {"pearson": float(pearsonr(lat, true)[0]), "spearman": float(spearmanr(lat, true)[0]),
                                   "latent_dist": lat.tolist()}
        return out

    # ---- memory proxy maps ------------------------------------------------------------------------------
    def stage_mpm(self) -> None:
        d = self._data()
        pos = np.load(self.work / "latent2d.npy")
        c = self.p.mpm
        crops = np.zeros((len(d.cache), 3, c.crop, c.crop), np.uint8)
        mpm = MemoryProxyMap(c)
        prev_traj = None
        for k, ref in enumerate(d.cache.refs):
            if ref.traj != prev_traj:
                mpm.reset()
                prev_traj = ref.traj
            # each kept frame stands for frame_stride executed steps: stamp it that many times
            for _ in range(self.p.frame_stride):
                mpm.add((float(pos[k, 0]), float(pos[k, 1])))
            crops[k] = (mpm.render_crop() * 255).round().astype(np.uint8)
        np.save(self.work / "mpm_crops.npy", crops)
