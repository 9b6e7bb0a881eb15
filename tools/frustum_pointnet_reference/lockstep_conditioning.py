#!/usr/bin/env python3
"""Is the 5-step training lockstep of the release's Frustum PointNet
well-conditioned?  PyTorch only.

Runs (all from the generator's initial state_dict, batch, draws):
  R32   float32, generator's draws (np.random.seed(seed + 1000 + s))
  R64   float64 (model.double(), inputs / gt double; the box structure keeps
        float64; mmcv stand-in kernels keep their f32 distance semantics)
  R32p  float32, the batch of 8 in reversed order (draws served so that every
        frustum gets exactly the draw it gets in R32, given the same mask)
under two schedules:
  warmup  the release's param_scheduler (mmengine LinearLR + ReduceOnPlateauLR
          built with mmengine's registry on the OptimWrapper; stepped after
          each optimizer step like ParamSchedulerHook.after_train_iter)
  const   constant lr = optim_wrapper lr (for contrast: not the release's)

It is the evidence for how crates/train/tests/release_parity.rs states its
five-step check (see README.md beside this file). Maintainer-only:
    /work/venv-mm/bin/python tools/frustum_pointnet_reference/lockstep_conditioning.py run
    /work/venv-mm/bin/python tools/frustum_pointnet_reference/lockstep_conditioning.py report
  env: HLCF_RELEASE_SRC (default /work/hlcf-release), HLCF_LOCKSTEP_OUT
  (default /tmp/hlcf-lockstep)
"""
import json
import sys
import time
import types
from pathlib import Path

import os

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import make_frustum_pointnet_fixtures as gen  # noqa: E402  (installs stand-in)

import numpy as np  # noqa: E402
import torch  # noqa: E402

RELEASE = Path(os.environ.get('HLCF_RELEASE_SRC', '/work/hlcf-release'))
OUT = Path(os.environ.get('HLCF_LOCKSTEP_OUT', '/tmp/hlcf-lockstep'))
FIXTURE = gen.REPO / 'tests' / 'fixtures' / 'frustum_pointnet'
SEED = 0
LOSSES = gen.LOSS_NAMES
NAMES = LOSSES + ['loss_total']


# ------------------------------------------------------------ set-up ----
def setup():
    gen.import_release(RELEASE)
    frustums = gen.load_frustums(REPO_DATA)
    inputs, samples = gen.make_samples(frustums, with_gt=False)
    model, cfg = gen.build_model(RELEASE, SEED, REPO_KEYS)
    s_bn = SEED + 100
    gen.calibrate_bn(model, inputs, samples, frustums, s_bn)
    gen.balance_seg(model, inputs, samples, frustums, s_bn + 10)
    gen.calibrate_bn(model, inputs, samples, frustums, s_bn + 20)
    model.eval()
    init_sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    # same as the committed checkpoint (bitwise)
    ck = torch.load(FIXTURE / 'release_random.pth', map_location='cpu')
    ck = ck['state_dict']
    assert list(ck) == list(init_sd)
    for k in init_sd:
        assert torch.equal(ck[k], init_sd[k]), k
    ids = gen.pick_train_batch(frustums)
    tb = [frustums[i] for i in ids]
    return model, cfg, tb, init_sd


REPO_DATA = gen.REPO.parent / 'shared' / 'data' / 'kitti' / 'training'
REPO_KEYS = gen.REPO.parent / 'shared' / 'reference' / \
    'release_frustum_pointnet_keys.tsv'


def patch_boxes_keep_f64():
    """BaseInstance3DBoxes.__init__ casts to float32; for the f64 run keep a
    float64 Tensor as float64 (default origin only, as used here)."""
    from mmdet3d.structures.bbox_3d.base_box3d import BaseInstance3DBoxes
    orig = BaseInstance3DBoxes.__init__
    if getattr(orig, '_keep64', False):
        return

    def init(self, tensor, box_dim=7, with_yaw=True, origin=(0.5, 0.5, 0)):
        orig(self, tensor, box_dim=box_dim, with_yaw=with_yaw, origin=origin)
        if isinstance(tensor, torch.Tensor) and \
                tensor.dtype == torch.float64 and tensor.numel() > 0:
            assert tuple(origin) == (0.5, 0.5, 0) and \
                tensor.shape[-1] == box_dim == 7
            self.tensor = tensor.clone()
    init._keep64 = True
    BaseInstance3DBoxes.__init__ = init


def make_inputs(tb, dtype):
    inputs, samples = gen.make_samples(tb, with_gt=True)
    if dtype == torch.float64:
        from mmdet3d.structures import LiDARInstance3DBoxes
        inputs = dict(points=[p.double() for p in inputs['points']])
        for ds, f in zip(samples, tb):
            mi = dict(ds.metainfo)
            ds.set_metainfo(dict(one_hot_vector=mi['one_hot_vector'].double()))
            ds.gt_instances_3d.bboxes_3d = LiDARInstance3DBoxes(
                torch.from_numpy(f['gt_box'][None].astype(np.float64)))
            assert ds.gt_instances_3d.bboxes_3d.tensor.dtype == torch.float64
    return inputs, samples


# ---------------------------------------------------- draws, forward ----
class DrawServer:
    """Stands in for the release module's `np`. Serves np.random.choice so
    that frustum perm[j] (original index) at batch position j gets exactly the
    draw it gets when the batch is in original order: the original-order
    stream of a RandomState(seed) (= np.random.seed(seed) + np.random.choice),
    first the B first-stage draws, then the second-stage draws of the frustums
    with positives, given the (current run's) masks."""

    def __init__(self, perm, ns, model, cap):
        self.perm, self.ns, self.model, self.cap = perm, ns, model, cap
        srv = self

        class _R:
            def __getattr__(self, name):
                return getattr(np.random, name)

            def choice(self, a, size=None, replace=True, p=None):
                return srv.choice(a, size, replace)
        self.random = _R()

    def __getattr__(self, name):
        return getattr(np, name)

    def start(self, seed):
        B = len(self.ns)
        N = min(max(self.ns), self.model.max_num_points_seg)
        self.N = N
        self.rs = np.random.RandomState(seed)
        self.s1 = []
        for n in self.ns:
            if n > N:
                self.s1.append(self.rs.choice(n, N, replace=False))
            else:
                self.s1.append(self.rs.choice(n, N - n, replace=True))
        self.k = 0
        self.s2 = None
        self.B = B

    def choice(self, a, size, replace):
        k = self.k
        self.k += 1
        B = self.B
        if k < B:
            i = self.perm[k]
            n = self.ns[i]
            assert a == n and size == (self.N if n > self.N else self.N - n)
            assert replace == (n <= self.N)
            return self.s1[i].copy()
        if self.s2 is None:
            lg = self.cap['seg_logits']
            mask = torch.argmax(lg.transpose(1, 2), dim=-1)
            npos_j = [int((mask[j] > 0.5).sum()) for j in range(B)]
            m = self.model
            S = max(m.min_num_points_seg, min(max(npos_j),
                                               m.max_num_points_seg))
            npos = [0] * B
            for j in range(B):
                npos[self.perm[j]] = npos_j[j]
            self.s2 = {}
            for i in range(B):
                if npos[i] > 0:
                    if npos[i] > S:
                        self.s2[i] = self.rs.choice(npos[i], S, replace=False)
                    else:
                        self.s2[i] = self.rs.choice(npos[i], S - npos[i],
                                                    replace=True)
            self.order2 = [self.perm[j] for j in range(B) if npos_j[j] > 0]
            self.S, self.npos = S, npos
        i = self.order2[k - B]
        assert a == self.npos[i]
        return self.s2[i].copy()


def forward_loss(model, inputs, samples, draw_seed, server=None):
    """model.loss() with the draws of draw_seed; returns losses and info
    (S, per-frustum mask in batch order)."""
    fpn = sys.modules['mmdet3d.models.detectors.frustum_pointnet']
    cap = {}
    orig_ef = model.extract_feat

    def ef(*a, **k):
        out = orig_ef(*a, **k)
        cap['seg_logits'] = out[0].detach()
        return out
    model.extract_feat = ef
    h = model.box_estimation_backbone.register_forward_pre_hook(
        lambda _m, inp: cap.__setitem__('S', inp[0].shape[1]))
    try:
        if server is None:
            fpn.np = np
            np.random.seed(draw_seed)
        else:
            server.cap = cap
            fpn.np = server
            server.start(draw_seed)
        losses = model.loss(inputs, samples)
    finally:
        fpn.np = np
        del model.extract_feat
        h.remove()
    mask = torch.argmax(cap['seg_logits'].transpose(1, 2), dim=-1) > 0.5
    return losses, dict(S=int(cap['S']), mask=mask)


# ---------------------------------------------------------- training ----
def build_schedulers(ow, cfg):
    from mmengine.registry import PARAM_SCHEDULERS
    import copy
    out = []
    for s in copy.deepcopy(cfg.param_scheduler):
        out.append(PARAM_SCHEDULERS.build(
            s, default_args=dict(optimizer=ow, epoch_length=1000)))
    return out


def train(model, cfg, tb, init_sd, dtype, schedule, perm=None, steps=5,
          threads=1, step1_only=False, sched_early=False, wd=None):
    torch.set_num_threads(threads)
    from mmengine.optim import build_optim_wrapper
    model.load_state_dict(init_sd)
    model.float()
    if dtype == torch.float64:
        model.double()
    model.train()
    for mod in model.modules():
        if isinstance(mod, torch.nn.Dropout):
            mod.p = 0.0
    B = len(tb)
    if perm is None:
        order, server = list(range(B)), None
    else:
        order = list(perm)
        server = DrawServer(order, [len(f['points']) for f in tb], model, {})
    btb = [tb[i] for i in order]
    inputs, samples = make_inputs(btb, dtype)
    ow = build_optim_wrapper(model, cfg.optim_wrapper)
    opt = ow.optimizer
    assert type(opt) is torch.optim.AdamW
    scheds = build_schedulers(ow, cfg) if schedule == 'warmup' else []
    if wd is not None:      # a deliberate bug: weight decay changed
        for g in opt.param_groups:
            g['weight_decay'] = wd
    if sched_early:         # a deliberate bug: scheduler stepped once early
        for sc in scheds:   # (lr of iteration k+1 used at iteration k)
            if not sc.by_epoch:
                sc.step()
    clip = dict(cfg.optim_wrapper.clip_grad)
    rec = []
    grads1 = None
    inv = np.argsort(order)
    for s in range(1, steps + 1):
        lr = opt.param_groups[0]['lr']
        losses, info = forward_loss(model, inputs, samples,
                                    SEED + 1000 + s, server)
        assert list(losses) == LOSSES
        total, _ = model.parse_losses(losses)
        opt.zero_grad()
        total.backward()
        params = [p for p in model.parameters()
                  if p.requires_grad and p.grad is not None]
        if s == 1:
            grads1 = {k: p.grad.detach().clone()
                      for k, p in model.named_parameters()
                      if p.grad is not None}
        gnorm = torch.nn.utils.clip_grad_norm_(params, **clip)
        if not step1_only:
            opt.step()
            for sc in scheds:      # ParamSchedulerHook.after_train_iter
                if not sc.by_epoch:
                    sc.step()
        d = {k: float(losses[k]) for k in LOSSES}
        d['loss_total'] = float(total)
        rec.append(dict(step=s, lr=lr, S=info['S'], grad_norm=float(gnorm),
                        losses=d, mask=info['mask'][inv].clone()))
        if step1_only:
            break
    final = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return rec, final, grads1


def frozen_losses(model, tb, init_sd, steps=5):
    """Control: the loss of each step's draws at w0 (no training)."""
    torch.set_num_threads(1)
    model.load_state_dict(init_sd)
    model.float()
    model.train()
    inputs, samples = make_inputs(tb, torch.float32)
    out = []
    with torch.no_grad():
        for s in range(1, steps + 1):
            model.load_state_dict(init_sd)   # BN running stats irrelevant
            losses, info = forward_loss(model, inputs, samples, SEED + 1000 + s)
            d = {k: float(losses[k]) for k in LOSSES}
            d['loss_total'] = sum(d[k] for k in LOSSES)
            out.append(dict(step=s, S=info['S'], losses=d))
    return out


# ------------------------------------------------- zero-grad params ----
def zero_grad_params(model, tb):
    """Parameters whose exact gradient is 0 in train mode: biases of a
    Conv/Linear whose output goes straight into a BatchNorm (batch stats)."""
    torch.set_num_threads(1)
    last = [None, None]   # the last Conv/Linear run and its output
    hs = []
    names = {m: n for n, m in model.named_modules()}

    def post(mod, _i, out):
        last[0], last[1] = mod, out
    for m in model.modules():
        if isinstance(m, (torch.nn.Conv1d, torch.nn.Conv2d, torch.nn.Linear)):
            hs.append(m.register_forward_hook(post))
    feeds = set()

    def bn_pre(mod, inp):
        src = last[0]
        if src is not None and inp[0] is last[1] and src.bias is not None:
            feeds.add((names[src] + '.bias', names[mod]))
    for m in model.modules():
        if isinstance(m, gen.BN_TYPES):
            hs.append(m.register_forward_pre_hook(bn_pre))
    model.train()
    inputs, samples = make_inputs(tb, torch.float32)
    with torch.no_grad():
        forward_loss(model, inputs, samples, SEED + 1001)
    for h in hs:
        h.remove()
    return sorted(feeds)


# ------------------------------------------------------------ metrics ----
def rel(a, b):
    return abs(a - b) / abs(b) if b != 0 else (0.0 if a == b else float('inf'))


def tensor_measures(a, b):
    a = a.double()
    b = b.double()
    d = a - b
    mb = float(b.abs().max())
    nb = float(b.norm())
    return (float(d.abs().max()) / mb if mb > 0 else float('inf'),
            float(d.norm()) / nb if nb > 0 else float('inf'))


def compare(runA, runB, init_sd, zero_set):
    """A vs B (B the reference)."""
    recA, fa = runA
    recB, fb = runB
    steps = []
    for sa, sb in zip(recA, recB):
        steps.append(dict(
            step=sa['step'], S=(sa['S'], sb['S']),
            mask_flips=int((sa['mask'] != sb['mask']).sum()),
            lr=(sa['lr'], sb['lr']),
            rel={k: rel(sa['losses'][k], sb['losses'][k]) for k in NAMES},
            grad_norm_rel=rel(sa['grad_norm'], sb['grad_norm'])))
    per = {}
    for k, w0 in init_sd.items():
        if not w0.is_floating_point():
            continue
        a, b = fa[k], fb[k]
        w0d = w0.double()
        per[k] = dict(
            w=tensor_measures(a, b),
            upd=tensor_measures(a.double() - w0d, b.double() - w0d),
            moved_b=float((b.double() - w0d).norm()) / max(
                float(w0d.norm()), 1e-300),
            is_buf=k.endswith(('running_mean', 'running_var')),
            zero_grad=k in zero_set, numel=w0.numel())
    return dict(steps=steps, per=per)


def summarize(cmp, include_zero):
    rows = {}
    for cat in ('param', 'buf'):
        sel = [(k, v) for k, v in cmp['per'].items()
               if v['is_buf'] == (cat == 'buf') and
               (include_zero or not v['zero_grad'])]
        out = {}
        for meas in ('w', 'upd'):
            for j, nm in enumerate(('max', 'l2')):
                vals = [(v[meas][j], k) for k, v in sel]
                worst = max(vals)
                out[f'{meas}_{nm}'] = worst
        rows[cat] = out
        rows[cat + '_n'] = len(sel)
    return rows


def global_measures(fa, fb, init_sd, keys):
    """all selected tensors concatenated."""
    a = torch.cat([fa[k].double().flatten() for k in keys])
    b = torch.cat([fb[k].double().flatten() for k in keys])
    w0 = torch.cat([init_sd[k].double().flatten() for k in keys])
    return dict(w=tensor_measures(a, b), upd=tensor_measures(a - w0, b - w0),
                moved_b=float((b - w0).norm() / w0.norm()),
                moved_b_max=float((b - w0).abs().max() / w0.abs().max()))


# --------------------------------------------------------------- main ----
def lr_table(model, cfg):
    """The lr of iterations 1..10 (and 999..1002) from mmengine's own
    schedulers, stepped like the runner."""
    from mmengine.optim import build_optim_wrapper
    ow = build_optim_wrapper(model, cfg.optim_wrapper)
    sc = build_schedulers(ow, cfg)
    lrs = []
    for it in range(1, 1003):
        lrs.append(ow.optimizer.param_groups[0]['lr'])
        ow.optimizer.step()   # no grads: no-op
        for s in sc:
            if not s.by_epoch:
                s.step()
    return dict(types=[type(s).__name__ for s in sc],
                by_epoch=[s.by_epoch for s in sc],
                lr_iter=[(i + 1, repr(lrs[i])) for i in
                         list(range(10)) + [998, 999, 1000, 1001]])


def cmd_run():
    t0 = time.time()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    OUT.mkdir(parents=True, exist_ok=True)
    model, cfg, tb, init_sd = setup()
    patch_boxes_keep_f64()
    print(f'setup {time.time() - t0:.1f} s', flush=True)
    res = dict(param_scheduler=[dict(d) for d in cfg.param_scheduler],
               optim=dict(cfg.optim_wrapper.optimizer))
    res['lr'] = lr_table(model, cfg)
    print(res['lr'], flush=True)
    zs = zero_grad_params(model, tb)
    res['zero_grad'] = zs
    zero_set = {p for p, _ in zs}
    print('zero-grad params', len(zs), flush=True)

    # ---- perturbation probe at step 1 (no update) ----
    B = len(tb)
    rev = list(range(B))[::-1]
    probe = {}
    t = time.time()
    r_a, _, g_a = train(model, cfg, tb, init_sd, torch.float32, 'const',
                        step1_only=True, threads=1)
    r_b, _, g_b = train(model, cfg, tb, init_sd, torch.float32, 'const',
                        step1_only=True, threads=2)
    r_c, _, g_c = train(model, cfg, tb, init_sd, torch.float32, 'const',
                        perm=list(range(B)), step1_only=True, threads=1)
    r_d, _, g_d = train(model, cfg, tb, init_sd, torch.float32, 'const',
                        perm=rev, step1_only=True, threads=1)
    r_e, _, g_e = train(model, cfg, tb, init_sd, torch.float64, 'const',
                        step1_only=True, threads=1)
    print(f'probe {time.time() - t:.1f} s', flush=True)

    def gdiff(ga, gb):
        worst = max((tensor_measures(ga[k], gb[k])[1], k) for k in gb
                    if k not in zero_set and float(gb[k].norm()) > 0)
        ga_ = torch.cat([ga[k].double().flatten() for k in gb
                         if k not in zero_set])
        gb_ = torch.cat([gb[k].double().flatten() for k in gb
                         if k not in zero_set])
        sign = float(((ga_ > 0) != (gb_ > 0)).double().mean())
        return dict(global_l2=tensor_measures(ga_, gb_)[1],
                    worst_tensor_l2=worst, sign_flip_frac=sign)
    for nm, (r, g) in dict(threads2=(r_b, g_b), server_identity=(r_c, g_c),
                           reversed=(r_d, g_d), f64=(r_e, g_e)).items():
        probe[nm] = dict(
            rel={k: rel(r[0]['losses'][k], r_a[0]['losses'][k])
                 for k in NAMES},
            exact=all(r[0]['losses'][k] == r_a[0]['losses'][k]
                      for k in NAMES) and all(torch.equal(g[k], g_a[k])
                                              for k in g_a),
            grad_vs_R32=gdiff(g, g_a),
            S=(r[0]['S'], r_a[0]['S']))
    # zero-grad params: gradient magnitudes at step 1 in f32 and f64
    zg = {}
    for p in sorted(zero_set):
        w = p[:-len('bias')] + 'weight'
        zg[p] = dict(f32=float(g_a[p].abs().max()),
                     f64=float(g_e[p].abs().max()),
                     weight_grad_f32=float(g_a[w].abs().max())
                     if w in g_a else None)
    res['zero_grad_step1_grads'] = zg
    res['probe'] = probe
    print(json.dumps(probe, indent=1), flush=True)

    # ---- the runs ----
    runs = {}
    for sched in ('warmup', 'const'):
        for nm, dt, perm in (('R32', torch.float32, None),
                             ('R64', torch.float64, None),
                             ('R32p', torch.float32, rev)):
            t = time.time()
            rec, fin, _ = train(model, cfg, tb, init_sd, dt, sched, perm=perm,
                                threads=1)
            runs[(sched, nm)] = (rec, fin)
            torch.save(dict(rec=rec, final=fin), OUT / f'{sched}_{nm}.pt')
            print(f'{sched} {nm} {time.time() - t:.1f} s  S=' +
                  str([r['S'] for r in rec]) + ' total=' +
                  str([r['losses']['loss_total'] for r in rec]), flush=True)
    # R32 const must equal the committed fixture (generator, 1 thread)
    from safetensors.torch import load_file
    fx = load_file(str(FIXTURE / 'train_release.safetensors'))
    rec, fin = runs[('const', 'R32')]
    fixture_check = dict(
        losses_equal=all(float(fx[f'step{r["step"]}.{k}'][0]) ==
                         np.float32(r['losses'][k]) for r in rec
                         for k in NAMES),
        final_equal=all(torch.equal(fx['final.' + k], v.float() if
                                    v.is_floating_point() else v)
                        for k, v in fin.items()
                        if 'final.' + k in fx and v.is_floating_point()),
        S_equal=[int(fx[f'step{r["step"]}.num_seg_points'][0]) == r['S']
                 for r in rec])
    res['fixture_check'] = fixture_check
    print('fixture check', fixture_check, flush=True)
    res['frozen'] = frozen_losses(model, tb, init_sd)
    res['runs'] = {f'{s}/{n}': [{k: v for k, v in r.items() if k != 'mask'}
                                for r in rec]
                   for (s, n), (rec, _) in runs.items()}
    cmps = {}
    for sched in ('warmup', 'const'):
        for a, b in (('R32', 'R64'), ('R32', 'R32p'), ('R32p', 'R64')):
            # B is the reference: R64, resp. R32
            ref, oth = (b, a) if b == 'R64' else (a, b)
            c = compare(runs[(sched, oth)], runs[(sched, ref)], init_sd,
                        zero_set)
            fa, fb = runs[(sched, oth)][1], runs[(sched, ref)][1]
            pk = [k for k, v in c['per'].items() if not v['is_buf']]
            pk_nz = [k for k in pk if k not in zero_set]
            bk = [k for k, v in c['per'].items() if v['is_buf']]
            c['global'] = dict(
                all=global_measures(fa, fb, init_sd, pk),
                nonzero=global_measures(fa, fb, init_sd, pk_nz),
                zero_only=global_measures(fa, fb, init_sd, sorted(zero_set)),
                bn_stats=global_measures(fa, fb, init_sd, bk))
            c['summary_all'] = summarize(c, True)
            c['summary_nonzero'] = summarize(c, False)
            cmps[f'{sched}/{oth}_vs_{ref}'] = c
    res['compare'] = cmps
    res['seconds'] = time.time() - t0
    with open(OUT / 'results.json', 'w') as f:
        json.dump(res, f, indent=1, default=str)
    print(f'done {time.time() - t0:.1f} s')


def cmd_report():
    res = json.load(open(OUT / 'results.json'))
    print('param_scheduler:', res['param_scheduler'])
    print('lr:', res['lr'])
    print('fixture check:', res['fixture_check'])
    print('\nzero-grad params (bias -> BN):', len(res['zero_grad']))
    for p, bn in res['zero_grad']:
        z = res['zero_grad_step1_grads'][p]
        print(f'  {p:60s} -> {bn:45s} |g|max f32 {z["f32"]:.2e} '
              f'f64 {z["f64"]:.2e}  (weight grad f32 {z["weight_grad_f32"]:.2e})')
    print('\nstep-1 probes vs R32 (1 thread):')
    for nm, p in res['probe'].items():
        print(f'  {nm:16s} exact={p["exact"]} S={p["S"]} total rel '
              f'{p["rel"]["loss_total"]:.2e} max-term rel '
              f'{max(p["rel"].values()):.2e}  grad global l2 '
              f'{p["grad_vs_R32"]["global_l2"]:.2e} worst '
              f'{p["grad_vs_R32"]["worst_tensor_l2"][0]:.2e} '
              f'({p["grad_vs_R32"]["worst_tensor_l2"][1]}) sign flips '
              f'{p["grad_vs_R32"]["sign_flip_frac"]:.2e}')
    print('\nruns:')
    for nm, rec in res['runs'].items():
        print(f'  {nm:12s} S={[r["S"] for r in rec]} lr=' +
              str([r['lr'] for r in rec]))
        print('     total=' + ', '.join(f'{r["losses"]["loss_total"]:.9g}'
                                        for r in rec))
    fr = res['frozen']
    print('  frozen w0   S=' + str([r['S'] for r in fr]) + ' total=' +
          ', '.join(f'{r["losses"]["loss_total"]:.9g}' for r in fr))
    for sched in ('warmup', 'const'):
        rec = res['runs'][f'{sched}/R64']
        l1 = rec[0]['losses']['loss_total']
        l5 = rec[4]['losses']['loss_total']
        print(f'  {sched}: R64 total step5 vs step1: {(l5 - l1) / l1:+.3e}; '
              'trained vs frozen-w0 (same draws) per step, max over terms:')
        for r, f in zip(rec, fr):
            print(f'     step {r["step"]}: total {rel(f["losses"]["loss_total"], r["losses"]["loss_total"]):.2e}'
                  f'  max term {max(rel(f["losses"][k], r["losses"][k]) for k in NAMES):.2e}'
                  f'  S {r["S"]} vs frozen {f["S"]}')
    for key, c in res['compare'].items():
        print(f'\n=== {key} ===')
        hdr = 'step  S(a,b)    flips ' + ' '.join(
            f'{k.replace("loss_", ""):>10s}' for k in NAMES)
        print(hdr)
        for s in c['steps']:
            print(f'{s["step"]:4d}  {str(tuple(s["S"])):9s} {s["mask_flips"]:5d} ' +
                  ' '.join(f'{s["rel"][k]:10.2e}' for k in NAMES))
        for lab, g in c['global'].items():
            print(f'  global {lab:9s}: w max {g["w"][0]:.2e} l2 {g["w"][1]:.2e} | '
                  f'upd max {g["upd"][0]:.2e} l2 {g["upd"][1]:.2e} | '
                  f'moved(ref) l2 {g["moved_b"]:.2e} max {g["moved_b_max"]:.2e}')
        for lab in ('summary_all', 'summary_nonzero'):
            sm = c[lab]
            for cat in ('param', 'buf'):
                o = sm[cat]
                print(f'  worst {lab[8:]:7s} {cat:5s} (n={sm[cat + "_n"]}): ' +
                      '; '.join(f'{m} {o[m][0]:.2e} [{o[m][1]}]'
                                for m in ('w_max', 'w_l2', 'upd_max',
                                          'upd_l2')))


def cmd_extra():
    """More perturbations / deliberate bugs (saved like the main runs)."""
    t0 = time.time()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    model, cfg, tb, init_sd = setup()
    patch_boxes_keep_f64()
    todo = [('warmup', 'R32t', dict(threads=2)),
            ('const', 'R32t', dict(threads=2)),
            ('warmup', 'R64p', dict(dtype=torch.float64,
                                    perm=list(range(len(tb)))[::-1])),
            ('warmup', 'BUG_lr_early', dict(sched_early=True)),
            ('warmup', 'BUG_no_wd', dict(wd=0.0)),
            ('warmup', 'BUG_wd_x10', dict(wd=0.1))]
    for sched, nm, kw in todo:
        t = time.time()
        dt = kw.pop('dtype', torch.float32)
        rec, fin, _ = train(model, cfg, tb, init_sd, dt, sched, **kw)
        torch.save(dict(rec=rec, final=fin), OUT / f'{sched}_{nm}.pt')
        print(f'{sched} {nm} {time.time() - t:.1f} s  S=' +
              str([r['S'] for r in rec]) + ' lr=' +
              str([r['lr'] for r in rec]), flush=True)
    torch.save(init_sd, OUT / 'init_sd.pt')
    print(f'done {time.time() - t0:.1f} s')


if __name__ == '__main__':
    {'run': cmd_run, 'report': cmd_report,
     'extra': cmd_extra}[sys.argv[1]]()
