import torch, copy
R='/work/tgt/runs/up-axis-quiet/checkpoints/'
p=torch.load(R+'pretrained.pt',weights_only=False,map_location='cpu')
f=torch.load(R+'learner.pt',weights_only=False,map_location='cpu')
def slim(d):
    return {k: d[k] for k in ['agent','task','mode','engine'] if k in d} | {'state_source': p.get('state_source'), 'updates': d['agent']['updates'], 'version': d['agent']['version']}
# A: final mu, pretrained H
a=copy.deepcopy(slim(f)); a['agent']['selector']=copy.deepcopy(p['agent']['selector'])
torch.save(a,'finalmu_preH.pt')
b=copy.deepcopy(slim(p)); b['agent']['selector']=copy.deepcopy(f['agent']['selector'])
torch.save(b,'premu_finalH.pt')
torch.save(slim(f),'final.pt')
